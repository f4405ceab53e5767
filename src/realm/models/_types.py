"""Types shared by every 2D model adapter (grounders and segmenters), real or simulated.

Boxes are always ``(x0, y0, x1, y1)`` (XYXY) in pixels of the ORIGINAL image given to the adapter,
x to the right, y down, continuous coordinates (pixel i covers [i, i+1)).
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

BoxXYXY = tuple[float, float, float, float]


def box_iou_xyxy(a: BoxXYXY, b: BoxXYXY) -> float:
    """IoU of two XYXY pixel boxes (x0 <= x1, y0 <= y1); 0 when the union is empty."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True)
class Grounding:
    """One grounder answer for one image and one query."""

    found: bool
    """Whether the model says the queried object is in the image (and gave a usable box)."""
    box_xyxy: BoxXYXY | None
    """Box in original-image pixels, XYXY, clipped to the image; None when not found."""
    label: str = ""
    """Short name of the object the model picked (e.g. "red mug")."""
    category: str = ""
    """Category word (e.g. "mug")."""
    explanation: str = ""
    """The model's short rationale."""
    raw_text: str = ""
    """The reply exactly as received (kept for reports and debugging)."""
    error: str | None = None
    """Why the answer is unusable (parse failure, timeout, server error), or None."""
    latency_s: float = 0.0
    """Wall-clock seconds spent obtaining this answer (model/server time, retries included)."""
    extra: dict = field(default_factory=dict)
    """Backend-specific details (score, attempts, model name, ...)."""


@dataclass(frozen=True, eq=False)
class ViewContext:
    """Ground truth of the exact view a model is asked about (a training view or a novel render).

    Only simulated models (evaluation tools) read it; real models accept and ignore it.
    Compared and hashed by identity (it holds an array).
    """

    key: str
    """Unique name of this view/render; seeds the simulated errors (same key -> same errors)."""
    gt_ids: np.ndarray
    """(H, W) integer instance ids of the view (0 = empty, 1..K = rows of the instance table)."""

    def __post_init__(self) -> None:
        from realm.errors import ConfigError

        if not isinstance(self.gt_ids, np.ndarray) or self.gt_ids.ndim != 2:
            raise ConfigError(f"ViewContext {self.key!r}: gt_ids must be a (H, W) array")
        if not np.issubdtype(self.gt_ids.dtype, np.integer):
            raise ConfigError(f"ViewContext {self.key!r}: gt_ids must be integer, got {self.gt_ids.dtype}")


@runtime_checkable
class Grounder(Protocol):
    """Anything that boxes the object a query means in an image."""

    name: str
    simulated: bool
    """True for evaluation tools that read ground truth (wrappers forward their inner model's)."""

    def ground(self, image: np.ndarray, query: str, *, context: ViewContext | None = None) -> Grounding:
        """image: (H, W, 3) uint8 RGB; ``context``: the view's ground truth (read by simulated models only).
        Never raises for bad model output (returns found=False + error)."""
        ...


async def _each(
    native: Any, sync: Any, images: Sequence[np.ndarray], query: str, concurrency: int
) -> list[Any]:
    """``native(img, query)`` (a coroutine function) or else ``sync`` in threads, for every image, at
    most ``concurrency`` in flight, in order."""
    sem = asyncio.Semaphore(max(1, concurrency))

    async def one(img: np.ndarray) -> Any:
        async with sem:
            if native is not None:
                return await native(img, query)
            return await asyncio.to_thread(sync, img, query)

    return list(await asyncio.gather(*(one(im) for im in images)))


async def aground_many(
    grounder: Grounder, images: Sequence[np.ndarray], query: str, *, concurrency: int = 8
) -> list[Grounding]:
    """Ground ``query`` in many images concurrently (at most ``concurrency`` in flight), in order.

    Uses the grounder's own ``aground`` coroutine when it has one, else runs ``ground`` in threads.
    """
    return await _each(getattr(grounder, "aground", None), grounder.ground, images, query, concurrency)


def ground_many(
    grounder: Grounder, images: Sequence[np.ndarray], query: str, *, concurrency: int = 8
) -> list[Grounding]:
    """Synchronous wrapper of :func:`aground_many`."""
    return asyncio.run(aground_many(grounder, images, query, concurrency=concurrency))


@dataclass(frozen=True)
class BoxMask:
    """A segmenter's answer for one box prompt."""

    mask: np.ndarray
    """(H, W) bool mask in original-image pixels."""
    score: float
    """The segmenter's confidence (predicted IoU for SAM)."""
    latency_s: float = 0.0


@runtime_checkable
class BoxSegmenter(Protocol):
    """Anything that turns a box prompt into a mask (SAM-like)."""

    name: str
    simulated: bool
    """True for evaluation tools that read ground truth (wrappers forward their inner model's)."""

    def segment(
        self,
        image: np.ndarray,
        box_xyxy: BoxXYXY,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> BoxMask:
        """image (H, W, 3) uint8; ``image_key`` identifies the image for embedding caching; ``context``:
        the view's ground truth (read by simulated models only)."""
        ...


@dataclass(frozen=True)
class InstanceMasks:
    """One view's instance masks (ids arbitrary per view unless ``associated``)."""

    view: str
    """Camera name the masks belong to."""
    ids: np.ndarray
    """(H, W) int32 id map; 0 = no mask."""
    associated: bool = False
    """True when ids are already consistent across views (skip association)."""


# ------------------------------------------------------------------------------------ several targets


@dataclass(frozen=True)
class GroundedBox:
    """One box of a multi-target answer (XYXY original-image pixels, clipped to the image)."""

    box_xyxy: BoxXYXY
    """Box in original-image pixels, XYXY."""
    label: str = ""
    """Short name of the object (e.g. "red mug")."""
    category: str = ""
    """Category word (e.g. "mug")."""
    explanation: str = ""
    """The model's short rationale for this object."""
    score: float | None = None
    """The model's confidence when it gave one."""
    extra: dict = field(default_factory=dict)
    """Per-box details (``model_values``, ``clipped``, ``swapped``, ``out_of_frame``)."""


@dataclass(frozen=True)
class MultiGrounding:
    """One grounder answer for one image and a query that may mean zero, one or several objects.

    Exactly one of three states: ``boxes`` non-empty (the objects the model boxed, most confident
    first when the model scored them, else in its order); ``absent`` (a clean "nothing here fits",
    ``explanation`` saying why); or ``error`` set (the answer is unusable). A single-object
    :class:`Grounding` maps to it with :meth:`from_grounding` and back with :meth:`first`.
    """

    boxes: tuple[GroundedBox, ...]
    """The boxed objects (empty when absent or unusable)."""
    absent: bool = False
    """Whether the model says no visible object fits the query (a clean answer, not an error)."""
    explanation: str = ""
    """The answer's overall rationale (for an absent answer: why nothing fits)."""
    raw_text: str = ""
    """The reply exactly as received."""
    error: str | None = None
    """Why the answer is unusable (parse failure, timeout, server error), or None."""
    latency_s: float = 0.0
    """Wall-clock seconds spent obtaining this answer."""
    extra: dict = field(default_factory=dict)
    """Backend-specific details (frame, format, model name, rejected boxes, ...)."""

    def __post_init__(self) -> None:
        states = (bool(self.boxes), self.absent, self.error is not None)
        assert sum(states) <= 1, f"MultiGrounding is boxes, absent or error, not several: {states}"

    @property
    def found(self) -> bool:
        """Whether at least one object was boxed."""
        return bool(self.boxes)

    def first(self) -> Grounding:
        """The answer as a single-object :class:`Grounding` (its first box; not found when there is none)."""
        if not self.boxes:
            return Grounding(
                found=False,
                box_xyxy=None,
                explanation=self.explanation,
                raw_text=self.raw_text,
                error=self.error,
                latency_s=self.latency_s,
                extra=dict(self.extra),
            )
        b = self.boxes[0]
        return Grounding(
            found=True,
            box_xyxy=b.box_xyxy,
            label=b.label,
            category=b.category,
            explanation=b.explanation or self.explanation,
            raw_text=self.raw_text,
            latency_s=self.latency_s,
            extra={**self.extra, **b.extra, **({"score": b.score} if b.score is not None else {})},
        )

    @staticmethod
    def from_grounding(g: Grounding) -> MultiGrounding:
        """A single-object answer as a multi-target one (one box, or absent, or the same error)."""
        if g.found and g.box_xyxy is not None:
            box = GroundedBox(g.box_xyxy, g.label, g.category, g.explanation, g.extra.get("score"))
            return MultiGrounding((box,), raw_text=g.raw_text, latency_s=g.latency_s, extra=dict(g.extra))
        return MultiGrounding(
            (),
            absent=g.error is None,
            explanation=g.explanation,
            raw_text=g.raw_text,
            error=g.error,
            latency_s=g.latency_s,
            extra=dict(g.extra),
        )


@runtime_checkable
class MultiGrounder(Protocol):
    """Anything that boxes every object a query means in an image (or says none is there)."""

    name: str

    def ground_multi(self, image: np.ndarray, query: str) -> MultiGrounding:
        """image: (H, W, 3) uint8 RGB. Never raises for bad model output (returns ``error`` set)."""
        ...


async def aground_multi_many(
    grounder: MultiGrounder, images: Sequence[np.ndarray], query: str, *, concurrency: int = 8
) -> list[MultiGrounding]:
    """:func:`aground_many` for multi-target answers (``aground_multi`` when the grounder has one)."""
    native = getattr(grounder, "aground_multi", None)
    return await _each(native, grounder.ground_multi, images, query, concurrency)


def ground_multi_many(
    grounder: MultiGrounder, images: Sequence[np.ndarray], query: str, *, concurrency: int = 8
) -> list[MultiGrounding]:
    """Synchronous wrapper of :func:`aground_multi_many`."""
    return asyncio.run(aground_multi_many(grounder, images, query, concurrency=concurrency))
