"""SAM 3 on a local transformers checkpoint: box segmenter (its tracker), concept segmenter, automatic masks.

One ``sam3:DIR`` spec; what the folder can do follows its config.json ``model_type``:

- ``sam3_video`` (the released ``facebook/sam3`` checkpoint: detector and tracker sharing one backbone):
  both roles;
- ``sam3`` (the detector alone, :class:`transformers.Sam3Model`): concept prompts only;
- ``sam3_tracker`` (the tracker alone, :class:`transformers.Sam3TrackerModel`): box prompts only.

Box prompts (:class:`Sam3TrackerSegmenter`) run SAM 3's tracker exactly like SAM 2 in
:class:`~realm.models.SamBoxSegmenter` (same prompt encoder and mask decoder interface, the image
stretched to the square input, mean = std = 0.5). From a ``sam3_video`` folder the tracker's weights are
taken the way transformers' own conversion mapping for ``sam3_tracker`` names them
(``tracker_model.*``, the shared ``detector_model.vision_encoder.backbone.*`` and ``tracker_neck.*``);
a weight the tracker lacks is a :class:`~realm.errors.ModelError`, never a silently random layer.

Concept prompts (:class:`Sam3ConceptSegmenter`) follow transformers' ``Sam3Processor`` and
``post_process_instance_segmentation``: the image stretched to the square input (bilinear, scaled to
[0, 1], normalised), the phrase tokenised by the checkpoint's CLIP tokenizer padded to 32 tokens; scores
are ``sigmoid(pred_logits) * sigmoid(presence_logits)``, instances above ``threshold`` are kept, boxes
(0-1 XYXY of the input) are scaled to the original size, masks are upsampled bilinearly to it and
thresholded at ``mask_threshold`` after a sigmoid. transformers' SAM 3 image processor needs
torchvision, which realm does not install, so the preprocessing is done here.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from realm._util import resolve_device
from realm.errors import ConfigError, ModelError
from realm.models._accounting import record_call
from realm.models._concept import ConceptInstance, ConceptMasks, concept_id_map
from realm.models._hf import (
    load_local_model,
    load_local_tokenizer,
    read_model_config,
    read_optional_json,
    require_transformers,
    resolve_dtype,
    resolve_model_dir,
)
from realm.models._resize import ResizeLongestSide, check_rgb_image
from realm.models._sam import SamBoxSegmenter
from realm.models._sam_amg import AmgConfig, SamAutomaticMaskGenerator
from realm.models._types import BoxMask, BoxXYXY, InstanceMasks, ViewContext

SAM3_MEAN: tuple[float, float, float] = (0.5, 0.5, 0.5)
"""SAM 3's per-channel pixel mean (transformers' Sam3ImageProcessor: IMAGENET_STANDARD_MEAN)."""
SAM3_STD: tuple[float, float, float] = (0.5, 0.5, 0.5)
"""SAM 3's per-channel pixel std."""
SAM3_TEXT_TOKENS = 32
"""Sam3Processor pads every phrase to this many tokens."""

SAM3_TRACKER_TYPES = ("sam3_tracker", "sam3_video")
"""model_types whose folder holds a SAM 3 tracker (box prompts)."""
SAM3_DETECTOR_TYPES = ("sam3", "sam3_video")
"""model_types whose folder holds a SAM 3 detector (concept prompts)."""
SAM3_TYPES = ("sam3", "sam3_tracker", "sam3_video")

# transformers' conversion mapping for 'sam3_tracker' (from a sam3_video checkpoint), as (pattern, target);
# a sam3_video checkpoint written by transformers 5.x's save_pretrained repeats the 'tracker_model.' prefix
_TRACKER_RENAMES: tuple[tuple[re.Pattern[str], str], ...] = (
    (re.compile(r"^detector_model\.vision_encoder\.backbone\."), "vision_encoder.backbone."),
    (re.compile(r"^tracker_neck\."), "vision_encoder.neck."),
    (re.compile(r"^tracker_model\.(?:tracker_model\.)?(.+)$"), r"\1"),
)


def sam3_model_type(model_dir: str | Path) -> tuple[Path, str]:
    """The folder and its config ``model_type``; :class:`ModelError` naming it when it is not SAM 3."""
    d = resolve_model_dir(model_dir)
    mt = read_model_config(d).get("model_type")
    if mt not in SAM3_TYPES:
        raise ModelError(f"{d}: model_type {mt!r} is not a SAM 3 model (supported: {', '.join(SAM3_TYPES)})")
    return d, str(mt)


class Sam3TrackerSegmenter(SamBoxSegmenter):
    """:class:`~realm.models.BoxSegmenter` on SAM 3's tracker (the SAM 2 role: a box -> one mask).

    Same options, embedding cache and accounting as :class:`~realm.models.SamBoxSegmenter`.
    """

    MODEL_CLASSES: ClassVar[dict[str, str]] = {t: "Sam3TrackerModel" for t in SAM3_TRACKER_TYPES}
    PIXEL_MEAN: ClassVar[tuple[float, float, float]] = SAM3_MEAN
    PIXEL_STD: ClassVar[tuple[float, float, float]] = SAM3_STD

    def _load(self, model_dir: str | Path) -> tuple[Any, Path, str]:
        d, mt = sam3_model_type(model_dir)
        if mt not in SAM3_TRACKER_TYPES:
            raise ModelError(
                f"{d}: a SAM 3 '{mt}' checkpoint has no tracker (box prompts need sam3_video or sam3_tracker)"
            )
        if mt == "sam3_tracker":
            return load_local_model(d, self.MODEL_CLASSES, what="SAM 3 tracker", dtype=self.dtype)
        tf = require_transformers()
        try:
            video_cfg = tf.Sam3VideoConfig.from_pretrained(d, local_files_only=True)
            tcfg = video_cfg.tracker_config
            model = tf.Sam3TrackerModel(tf.Sam3TrackerConfig(**tcfg.to_dict()))
        except Exception as e:
            raise ModelError(f"{d}: could not build the SAM 3 tracker ({type(e).__name__}: {e})") from e
        _load_renamed(model, d, _TRACKER_RENAMES, what="SAM 3 tracker")
        return model.to(self.dtype), d, mt


def _load_renamed(
    model: torch.nn.Module, model_dir: Path, renames: tuple[tuple[re.Pattern[str], str], ...], *, what: str
) -> None:
    """Load ``model``'s weights from the folder's safetensors files, keys renamed by the first matching
    pattern (keys no pattern matches are not the model's); ModelError naming the folder when a weight
    of the model is absent or has another shape."""
    from safetensors.torch import load_file

    files = sorted(model_dir.glob("*.safetensors"))
    if not files:
        raise ModelError(f"{model_dir}: no *.safetensors weights")
    state: dict[str, torch.Tensor] = {}
    for f in files:
        for k, v in load_file(str(f)).items():
            for pat, repl in renames:
                if pat.search(k):
                    state[pat.sub(repl, k)] = v
                    break
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    wrong = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or wrong:
        bad = (missing + wrong)[:3]
        raise ModelError(
            f"{model_dir}: the {what} weights are incomplete ({len(missing)} missing, {len(wrong)} of "
            f"another shape, e.g. {', '.join(bad)})"
        )
    model.load_state_dict({k: state[k] for k in own}, strict=True)


class Sam3ConceptSegmenter:
    """:class:`~realm.models._concept.ConceptSegmenter` on SAM 3's detector: a noun phrase -> every
    instance (mask, box, score) in the image, several images per forward pass.

    ``threshold``: instances scoring at most this are dropped (transformers' default 0.3);
    ``mask_threshold``: mask probabilities above this are inside (0.5); ``batch_size``: images per
    forward pass in :meth:`segment_concept_batch`.
    """

    answers_concepts = True
    """This model answers concept prompts."""
    records_calls = True
    """Each image asked is recorded into the active QueryAccounting as one segmenter call."""
    simulated = False
    """A real model (it never reads ground truth)."""

    def __init__(
        self,
        model_dir: str | Path,
        *,
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "float32",
        threshold: float = 0.3,
        mask_threshold: float = 0.5,
        batch_size: int = 8,
    ):
        if not 0.0 <= threshold < 1.0 or not 0.0 < mask_threshold < 1.0:
            raise ConfigError(
                f"threshold {threshold:g} / mask_threshold {mask_threshold:g}: must lie in [0, 1)"
            )
        if batch_size < 1:
            raise ConfigError(f"batch_size {batch_size}: must be >= 1")
        d, mt = sam3_model_type(model_dir)
        if mt not in SAM3_DETECTOR_TYPES:
            raise ModelError(
                f"{d}: a SAM 3 '{mt}' checkpoint has no detector (concept prompts need sam3_video or sam3)"
            )
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        (model, info), self.model_dir, self.model_type = load_local_model(
            d,
            {t: "Sam3Model" for t in SAM3_DETECTOR_TYPES},
            what="SAM 3 detector",
            dtype=self.dtype,
            output_loading_info=True,
        )
        missing = list(info.get("missing_keys") or [])
        if missing:
            raise ModelError(
                f"{d}: the SAM 3 detector weights are incomplete ({len(missing)} missing, e.g. {missing[0]})"
            )
        self.model = model.to(device=self.device, dtype=self.dtype).eval()
        self.tokenizer = load_local_tokenizer(self.model_dir)
        self.threshold = float(threshold)
        self.mask_threshold = float(mask_threshold)
        self.batch_size = int(batch_size)
        self.image_size = int(self.model.config.vision_config.image_size)
        prep = read_optional_json(self.model_dir / "preprocessor_config.json")
        self.pixel_mean = tuple(float(v) for v in prep.get("image_mean", SAM3_MEAN))
        self.pixel_std = tuple(float(v) for v in prep.get("image_std", SAM3_STD))
        self.name = f"sam3-concept:{self.model_dir.name}"
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ inputs
    def transform_for(self, orig_hw: tuple[int, int]) -> ResizeLongestSide:
        """The image is stretched to the square input (no padding), as Sam3ImageProcessor resizes."""
        return ResizeLongestSide(orig_hw, self.image_size, preserve_aspect=False)

    def encode_text(self, phrase: str, n: int) -> dict[str, torch.Tensor]:
        """input_ids and attention_mask (n, 32) of ``phrase`` (padded to the processor's 32 tokens)."""
        enc = self.tokenizer(
            [phrase], padding="max_length", max_length=SAM3_TEXT_TOKENS, truncation=True, return_tensors="pt"
        )
        return {k: enc[k].repeat(n, 1).to(self.device) for k in ("input_ids", "attention_mask")}

    def pixel_values(self, images: list[np.ndarray]) -> torch.Tensor:
        """(B, 3, S, S) model input of ``images`` (each (H, W, 3) uint8)."""
        return torch.cat(
            [
                self.transform_for(check_rgb_image(im)).pixel_values(
                    im, mean=self.pixel_mean, std=self.pixel_std, device=self.device, dtype=self.dtype
                )
                for im in images
            ]
        )

    # ------------------------------------------------------------------ post-processing
    def post_process(self, outputs: Any, sizes_hw: list[tuple[int, int]], phrase: str) -> list[ConceptMasks]:
        """The model outputs of a batch -> one :class:`ConceptMasks` per image (see the module docstring)."""
        scores = outputs.pred_logits.float().sigmoid()
        if outputs.presence_logits is not None:
            scores = scores * outputs.presence_logits.float().sigmoid()
        out = []
        for b, (h, w) in enumerate(sizes_hw):
            keep = torch.nonzero(scores[b] > self.threshold).flatten()
            keep = keep[torch.argsort(scores[b][keep], descending=True)]
            boxes = outputs.pred_boxes[b][keep].float() * torch.tensor([w, h, w, h], device=keep.device)
            insts: list[ConceptInstance] = []
            if len(keep):
                probs = F.interpolate(
                    outputs.pred_masks[b][keep][None].float().sigmoid(),
                    size=(h, w),
                    mode="bilinear",
                    align_corners=False,
                )[0]
                masks = (probs > self.mask_threshold).cpu().numpy()
                for j in range(len(keep)):
                    insts.append(
                        ConceptInstance(
                            masks[j], _clip_box(boxes[j].tolist(), w, h), float(scores[b][keep[j]])
                        )
                    )
            out.append(
                ConceptMasks(phrase, tuple(insts), extra={"model": self.name, "threshold": self.threshold})
            )
        return out

    # ------------------------------------------------------------------ public
    def segment_concept(
        self,
        image: np.ndarray,
        phrase: str,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> ConceptMasks:
        """Every instance of ``phrase`` in ``image`` (H, W, 3) uint8; ``context`` is ignored."""
        return self.segment_concept_batch([image], phrase)[0]

    def segment_concept_batch(
        self,
        images: list[np.ndarray],
        phrase: str,
        *,
        image_keys: list[str | None] | None = None,
        contexts: list[ViewContext | None] | None = None,
    ) -> list[ConceptMasks]:
        """:meth:`segment_concept` for several images, ``batch_size`` per forward pass; a failed pass is
        reported in its images' ``error``, not raised."""
        phrase = " ".join(str(phrase).split()).lower()
        out: list[ConceptMasks] = []
        for s in range(0, len(images), self.batch_size):
            chunk = images[s : s + self.batch_size]
            sizes = [check_rgb_image(im) for im in chunk]
            t0 = time.perf_counter()
            try:
                with self._lock, torch.inference_mode():
                    outputs = self.model(
                        pixel_values=self.pixel_values(chunk), **self.encode_text(phrase, len(chunk))
                    )
                answers = self.post_process(outputs, sizes, phrase)
            except Exception as e:  # a failed pass (OOM, ...) is reported like a server error
                why = f"segmentation failed: {type(e).__name__}: {e}".splitlines()[0]
                answers = [ConceptMasks(phrase, (), error=why, extra={"model": self.name}) for _ in chunk]
            dt = (time.perf_counter() - t0) / len(chunk)
            for (h, w), a in zip(sizes, answers, strict=True):
                record_call("sam", issued=t0, orig_wh=(w, h), ok=a.error is None)
                out.append(ConceptMasks(a.phrase, a.instances, dt, a.error, a.extra))
        return out


class Sam3Segmenter:
    """What a ``sam3:DIR`` folder can do, in one object: box prompts through its tracker
    (:class:`Sam3TrackerSegmenter`) and concept prompts through its detector
    (:class:`Sam3ConceptSegmenter`); each part is loaded on first use.

    ``answers_concepts`` is True when the folder has a detector; a box prompt on a folder without a
    tracker (or a concept prompt without a detector) is a :class:`~realm.errors.ModelError` naming it.
    """

    records_calls = True
    """Both parts record their calls into the active QueryAccounting."""
    simulated = False
    """A real model (it never reads ground truth)."""

    def __init__(self, model_dir: str | Path, *, device: str = "auto", **options: Any):
        self.model_dir, self.model_type = sam3_model_type(model_dir)
        self.device = device
        self.options = dict(options)
        self.name = f"sam3:{self.model_dir.name}"
        self.answers_concepts = self.model_type in SAM3_DETECTOR_TYPES
        """True when the folder holds SAM 3's detector (concept prompts)."""
        self._tracker: Sam3TrackerSegmenter | None = None
        self._detector: Sam3ConceptSegmenter | None = None
        self._lock = threading.Lock()

    @property
    def tracker(self) -> Sam3TrackerSegmenter:
        """The box segmenter (loaded on first use)."""
        with self._lock:
            if self._tracker is None:
                keys = ("dtype", "multimask", "mask_threshold", "cache_size")
                self._tracker = Sam3TrackerSegmenter(
                    self.model_dir, device=self.device, **{k: v for k, v in self.options.items() if k in keys}
                )
            return self._tracker

    @property
    def detector(self) -> Sam3ConceptSegmenter:
        """The concept segmenter (loaded on first use)."""
        with self._lock:
            if self._detector is None:
                keys = ("dtype", "threshold", "concept_mask_threshold", "batch_size")
                kw = {k: v for k, v in self.options.items() if k in keys}
                if "concept_mask_threshold" in kw:
                    kw["mask_threshold"] = kw.pop("concept_mask_threshold")
                self._detector = Sam3ConceptSegmenter(self.model_dir, device=self.device, **kw)
            return self._detector

    def segment(
        self,
        image: np.ndarray,
        box_xyxy: BoxXYXY,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> BoxMask:
        """One box prompt through the tracker (see :meth:`SamBoxSegmenter.segment`)."""
        return self.tracker.segment(image, box_xyxy, image_key=image_key)

    def segment_concept(
        self,
        image: np.ndarray,
        phrase: str,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> ConceptMasks:
        """Every instance of ``phrase`` through the detector (see :class:`Sam3ConceptSegmenter`)."""
        return self.detector.segment_concept(image, phrase)

    def segment_concept_batch(
        self,
        images: list[np.ndarray],
        phrase: str,
        *,
        image_keys: list[str | None] | None = None,
        contexts: list[ViewContext | None] | None = None,
    ) -> list[ConceptMasks]:
        """:meth:`Sam3ConceptSegmenter.segment_concept_batch`."""
        return self.detector.segment_concept_batch(images, phrase)


def _clip_box(box: list[float], w: int, h: int) -> BoxXYXY:
    x0, y0, x1, y1 = (float(v) for v in box)
    x0, x1 = sorted((min(max(x0, 0.0), w), min(max(x1, 0.0), w)))
    y0, y1 = sorted((min(max(y0, 0.0), h), min(max(y1, 0.0), h)))
    return x0, y0, x1, y1


def sam3_instance_masks(
    model_dir: str | Path,
    views: Iterable[tuple[str, np.ndarray]],
    *,
    phrases: Sequence[str] = (),
    device: str = "auto",
    min_score: float = 0.0,
    amg: AmgConfig | None = None,
) -> Iterator[InstanceMasks]:
    """Mask source of a SAM 3 folder: for each ``(view name, (H, W, 3) uint8 image)`` its instance ids
    (arbitrary per view, ``associated=False``), lazily.

    With ``phrases``: concept masks, every instance of every phrase through the detector, painted by
    :func:`~realm.models._concept.concept_id_map` (the more confident instance keeps an overlap). Without:
    automatic masks, SAM 3's tracker prompted with a point grid (:class:`SamAutomaticMaskGenerator`,
    options ``amg``).
    """

    words = [" ".join(p.split()) for p in phrases if p.strip()]
    if words:
        det = Sam3ConceptSegmenter(model_dir, device=device)
        for name, image in views:
            answers = [det.segment_concept(image, w) for w in words]
            bad = next((a.error for a in answers if a.error), None)
            if bad:
                raise ModelError(f"{det.model_dir}: view {name!r}: {bad}")
            yield InstanceMasks(name, concept_id_map(answers, image.shape[:2], min_score=min_score))
        return
    gen = SamAutomaticMaskGenerator(Sam3TrackerSegmenter(model_dir, device=device), config=amg)
    for name, image in views:
        yield InstanceMasks(name, gen.generate_id_map(image, image_key=name))
