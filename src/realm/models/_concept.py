"""Concept segmentation: a short noun phrase -> every instance of it in an image (mask, box, score).

This is what SAM 3 calls Promptable Concept Segmentation: "the red mug" or "chair" is answered in one
segmenter pass per view, with no MLLM round. Boxes follow :mod:`realm.models._types` (XYXY pixels of the
original image, continuous coordinates). A model answers concept prompts when it has
``segment_concept`` and its ``answers_concepts`` attribute is true (:func:`answers_concepts`): one SAM 3
folder may hold a tracker only, and then it does not.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from realm.errors import ConfigError
from realm.models._accounting import record_call
from realm.models._types import BoxXYXY, GroundedBox, Grounding, MultiGrounding, ViewContext


@dataclass(frozen=True)
class ConceptInstance:
    """One instance of the phrase in one image."""

    mask: np.ndarray
    """(H, W) bool mask in original-image pixels."""
    box_xyxy: BoxXYXY
    """The model's box of the instance, XYXY original-image pixels, clipped to the image."""
    score: float
    """The model's confidence that this is an instance of the phrase (SAM 3: detection x presence)."""


@dataclass(frozen=True)
class ConceptMasks:
    """A concept segmenter's answer for one image and one phrase."""

    phrase: str
    """The noun phrase asked."""
    instances: tuple[ConceptInstance, ...]
    """The instances above the model's score threshold, most confident first (empty: none there)."""
    latency_s: float = 0.0
    """Wall-clock seconds of this answer (its share of a batch when several images were asked at once)."""
    error: str | None = None
    """Why the answer is unusable (a failed forward pass), or None."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Backend details (model name, input size, threshold)."""

    @property
    def found(self) -> bool:
        """Whether at least one instance was segmented."""
        return bool(self.instances)


@runtime_checkable
class ConceptSegmenter(Protocol):
    """Anything that segments every instance of a noun phrase in an image."""

    name: str

    def segment_concept(
        self,
        image: np.ndarray,
        phrase: str,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> ConceptMasks:
        """image (H, W, 3) uint8; ``context``: the view's ground truth (read by simulated models only).
        Never raises for what the model outputs (an unusable answer has ``error`` set)."""
        ...


def answers_concepts(model: object) -> bool:
    """True when ``model`` answers concept prompts (has ``segment_concept`` and ``answers_concepts``)."""
    return callable(getattr(model, "segment_concept", None)) and bool(
        getattr(model, "answers_concepts", False)
    )


def segment_concept_many(
    model: ConceptSegmenter,
    images: Sequence[np.ndarray],
    phrase: str,
    *,
    keys: Sequence[str | None] | None = None,
    contexts: Sequence[ViewContext | None] | None = None,
) -> list[ConceptMasks]:
    """``phrase`` in every image: one batch through the model's ``segment_concept_batch`` when it has one
    (SAM 3: one forward pass for all views), else one call per image; in order."""
    keys = list(keys) if keys is not None else [None] * len(images)
    ctx = list(contexts) if contexts is not None else [None] * len(images)
    batch = getattr(model, "segment_concept_batch", None)
    if batch is not None:
        return list(batch(list(images), phrase, image_keys=keys, contexts=ctx))
    out = []
    for im, k, c in zip(images, keys, ctx, strict=True):
        kw = {} if c is None else {"context": c}
        out.append(model.segment_concept(im, phrase, image_key=k, **kw))
    return out


def concept_id_map(
    answers: Sequence[ConceptMasks], hw: tuple[int, int], *, min_score: float = 0.0
) -> np.ndarray:
    """(H, W) int32 instance ids of one view from the answers to several phrases (1, 2, ... in the order
    the instances are painted; 0 = none): lower-scored instances first, so where two overlap the more
    confident one keeps the pixel. Instances below ``min_score`` are left out."""
    items = [inst for a in answers for inst in a.instances if inst.score >= min_score]
    ids = np.zeros(hw, np.int32)
    for k, inst in enumerate(sorted(items, key=lambda i: i.score), start=1):
        if inst.mask.shape != tuple(hw):
            raise ConfigError(f"concept mask of size {inst.mask.shape}: the view is {tuple(hw)}")
        ids[inst.mask] = k
    # renumber densely (an instance painted over entirely leaves a gap)
    present = np.unique(ids[ids > 0])
    lut = np.zeros(len(items) + 1, np.int32)
    lut[present] = np.arange(1, len(present) + 1, dtype=np.int32)
    return lut[ids]


class ConceptGrounder:
    """A concept segmenter seen as a :class:`~realm.models.Grounder` and
    :class:`~realm.models.MultiGrounder`: the phrase's instances as boxes, most confident first, with
    their scores (no MLLM). ``ground`` answers the most confident instance, ``ground_multi`` every
    instance scoring at least ``min_score`` (none: a clean "absent" answer). Each image asked is one
    segmenter call in the active QueryAccounting."""

    records_calls = True
    """Calls are recorded here (as segmenter calls), never as MLLM calls."""

    def __init__(self, segmenter: ConceptSegmenter, *, min_score: float = 0.0):
        self.segmenter = segmenter
        self.min_score = float(min_score)
        self.name = f"concept:{segmenter.name}"
        self.simulated = bool(getattr(segmenter, "simulated", False))
        """The concept segmenter's (a wrapper forwards its inner model's)."""

    def _instances(
        self, image: np.ndarray, phrase: str, context: ViewContext | None
    ) -> tuple[ConceptMasks, list[ConceptInstance]]:
        t0 = time.perf_counter()
        if context is None:  # a real model: no ground-truth keyword at all
            a = self.segmenter.segment_concept(image, phrase)
        else:
            a = self.segmenter.segment_concept(image, phrase, context=context)
        if not getattr(self.segmenter, "records_calls", False):
            wh = (int(image.shape[1]), int(image.shape[0]))
            record_call("sam", issued=t0, image_wh=wh, orig_wh=wh, ok=a.error is None)
        return a, [i for i in a.instances if i.score >= self.min_score]

    def ground(self, image: np.ndarray, query: str, *, context: ViewContext | None = None) -> Grounding:
        """The most confident instance's box (not found when there is none)."""
        return self.ground_multi(image, query, context=context).first()

    def ground_multi(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Every instance's box (absent when there is none; ``error`` when the segmenter failed)."""
        a, insts = self._instances(image, query, context)
        extra = {"route": "concept", "model": self.segmenter.name, **a.extra}
        if a.error is not None:
            return MultiGrounding((), error=a.error, latency_s=a.latency_s, extra=extra)
        if not insts:
            why = f"the concept segmenter found no instance of {query!r}"
            return MultiGrounding((), absent=True, explanation=why, latency_s=a.latency_s, extra=extra)
        boxes = tuple(GroundedBox(i.box_xyxy, label=query, score=i.score) for i in insts)
        return MultiGrounding(boxes, latency_s=a.latency_s, extra=extra)
