"""SAM / SAM 2 box-to-mask segmenter on a local ``transformers`` checkpoint.

The image encoder (the expensive part) runs once per rendered view; its embedding is kept in a small LRU
cache keyed by ``image_key`` (or a hash of the pixels), so every further prompt on that view only runs the
prompt encoder and the mask decoder.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from realm._util import resolve_device
from realm.errors import ConfigError, ModelError
from realm.models._accounting import record_call
from realm.models._hf import load_local_model, options_of, read_optional_json, resolve_dtype
from realm.models._resize import IMAGENET_MEAN, IMAGENET_STD, ResizeLongestSide, check_rgb_image
from realm.models._types import BoxMask, BoxXYXY, ViewContext

SAM_MODEL_CLASSES: dict[str, str] = {"sam": "SamModel", "sam2": "Sam2Model"}
"""config.json ``model_type`` -> transformers class this module can drive."""

PIXEL_CENTRE_SHIFT = 0.5
"""SAM's prompt encoder treats coordinates as pixel indices and adds 0.5 to reach the pixel centre; our
coordinates are continuous (pixel i covers [i, i+1)), so we subtract it before calling the model."""


@dataclass(frozen=True)
class SamSegmenterConfig:
    """Options of :class:`SamBoxSegmenter` (exposed through tyro)."""

    model_dir: Path
    """Local SAM / SAM 2 transformers directory (config.json + weights), or a repo id already in the HF cache."""
    device: str = "auto"
    """Torch device: "auto" (CUDA if available), "cpu", "cuda", "cuda:1", ..."""
    dtype: str = "float32"
    """Weights dtype: float32, float16, bfloat16 or auto (bf16/fp16 on CUDA, fp32 on CPU)."""
    multimask: bool = False
    """Ask for SAM's 3 candidate masks per box and keep the one with the highest predicted IoU (False: the
    single-mask output, which SAM recommends for unambiguous box prompts)."""
    mask_threshold: float = 0.0
    """Mask logits above this are inside the mask (SAM: 0)."""
    cache_size: int = 8
    """How many image embeddings (rendered views) to keep in the LRU cache."""


@dataclass(frozen=True)
class SamImageState:
    """One image encoded by SAM: what every prompt on that image needs."""

    key: str
    """Cache key (from ``image_key`` or a hash of the pixels)."""
    transform: ResizeLongestSide
    """Original <-> model-input frame of this image."""
    embeddings: torch.Tensor | tuple[torch.Tensor, ...]
    """SAM: (1, C, h, w) image embedding; SAM 2: the feature pyramid, coarsest level last."""


class SamBoxSegmenter:
    """:class:`~realm.models.BoxSegmenter` backed by transformers ``SamModel`` or ``Sam2Model``.

    ``segment(image, box)`` returns the mask in ORIGINAL image pixels (low-res logits upscaled, padding
    removed, thresholded at ``mask_threshold``). Boxes are XYXY continuous pixels of the original image.
    """

    MODEL_CLASSES: ClassVar[dict[str, str]] = SAM_MODEL_CLASSES
    """config.json ``model_type`` -> transformers class this segmenter loads."""
    PIXEL_MEAN: ClassVar[tuple[float, float, float]] = IMAGENET_MEAN
    """Per-channel mean where the checkpoint's preprocessor_config.json gives none."""
    PIXEL_STD: ClassVar[tuple[float, float, float]] = IMAGENET_STD
    """Per-channel std where the checkpoint's preprocessor_config.json gives none."""
    simulated = False
    """A real model (it never reads ground truth)."""

    def __init__(
        self,
        model_dir: str | Path,
        *,
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "float32",
        multimask: bool = False,
        mask_threshold: float = 0.0,
        cache_size: int = 8,
    ):
        if cache_size < 1:
            raise ConfigError(f"cache_size {cache_size}: must be >= 1")
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        model, self.model_dir, model_type = self._load(model_dir)
        self.model = model.to(device=self.device, dtype=self.dtype).eval()
        self.model_type: str = model_type
        self.multimask = bool(multimask)
        self.mask_threshold = float(mask_threshold)
        self.cache_size = int(cache_size)
        self.name = f"{model_type}:{self.model_dir.name}"

        # The square frame the prompt encoder normalises coordinates by (= the vision input side).
        self.target_length = int(self.model.config.prompt_encoder_config.image_size)
        prep = read_optional_json(self.model_dir / "preprocessor_config.json")
        self.pixel_mean = tuple(float(v) for v in prep.get("image_mean", self.PIXEL_MEAN))
        self.pixel_std = tuple(float(v) for v in prep.get("image_std", self.PIXEL_STD))
        if len(self.pixel_mean) != 3 or len(self.pixel_std) != 3:
            raise ModelError(f"{self.model_dir}/preprocessor_config.json: image_mean/image_std need 3 values")

        self._cache: OrderedDict[str, SamImageState] = OrderedDict()
        self._lock = threading.RLock()

    def _load(self, model_dir: str | Path) -> tuple[Any, Path, str]:
        """(model on CPU, its directory, its model_type) of a checkpoint of :attr:`MODEL_CLASSES`."""
        return load_local_model(model_dir, self.MODEL_CLASSES, what="SAM model", dtype=self.dtype)

    @classmethod
    def from_config(cls, cfg: SamSegmenterConfig) -> SamBoxSegmenter:
        return cls(**options_of(cfg))

    # ------------------------------------------------------------------ encoder
    def transform_for(self, orig_hw: tuple[int, int]) -> ResizeLongestSide:
        """The frame map SAM (pad to square) or SAM 2 (stretch to square) uses for an image of this size."""
        return ResizeLongestSide(orig_hw, self.target_length, preserve_aspect=self.model_type == "sam")

    def image_state(self, image: np.ndarray, *, image_key: str | None = None) -> SamImageState:
        """Encode ``image`` (H, W, 3) uint8, or return its cached encoding."""
        transform = self.transform_for(check_rgb_image(image))
        key = _cache_key(image, image_key)
        with self._lock:
            state = self._cache.get(key)
            if state is not None:
                self._cache.move_to_end(key)
                return state
            pixel_values = transform.pixel_values(
                image, mean=self.pixel_mean, std=self.pixel_std, device=self.device, dtype=self.dtype
            )
            with torch.inference_mode():
                emb = self.model.get_image_embeddings(pixel_values)
            embeddings = tuple(emb) if isinstance(emb, list | tuple) else emb
            state = SamImageState(key=key, transform=transform, embeddings=embeddings)
            self._cache[key] = state
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
            return state

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    # ------------------------------------------------------------------ decoder
    def decode(
        self,
        state: SamImageState,
        *,
        points_xy: torch.Tensor | np.ndarray | None = None,
        point_labels: torch.Tensor | np.ndarray | None = None,
        boxes_xyxy: torch.Tensor | np.ndarray | None = None,
        multimask: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompt encoder + mask decoder on a cached embedding, for B prompts at once.

        points_xy: (B, P, 2) original pixels; point_labels: (B, P) 1 = foreground, 0 = background;
        boxes_xyxy: (B, 4) original pixels. Returns low-res logits (B, M, h, w) float32 over the input
        square and predicted IoUs (B, M) float32; M = 3 with ``multimask`` else 1.
        """
        if points_xy is None and boxes_xyxy is None:
            raise ConfigError("decode needs points_xy or boxes_xyxy")
        tr = state.transform
        kwargs: dict = {}
        b = None
        if points_xy is not None:
            pts = torch.as_tensor(points_xy, dtype=torch.float32, device=self.device)
            assert pts.ndim == 3 and pts.shape[-1] == 2, pts.shape
            b = pts.shape[0]
            if point_labels is None:
                labels = torch.ones(pts.shape[:2], dtype=torch.int32, device=self.device)
            else:
                labels = torch.as_tensor(point_labels, device=self.device).to(torch.int32)
            assert labels.shape == pts.shape[:2], (labels.shape, pts.shape)
            kwargs["input_points"] = (tr.points_to_input(pts) - PIXEL_CENTRE_SHIFT)[None]  # (1, B, P, 2)
            kwargs["input_labels"] = labels[None]  # (1, B, P)
        if boxes_xyxy is not None:
            boxes = torch.as_tensor(boxes_xyxy, dtype=torch.float32, device=self.device)
            assert boxes.ndim == 2 and boxes.shape[-1] == 4, boxes.shape
            assert b is None or boxes.shape[0] == b, (boxes.shape, b)
            b = boxes.shape[0]
            kwargs["input_boxes"] = (tr.boxes_to_input(boxes) - PIXEL_CENTRE_SHIFT)[None]  # (1, B, 4)
        emb = list(state.embeddings) if isinstance(state.embeddings, tuple) else state.embeddings
        with self._lock, torch.inference_mode():
            out = self.model(image_embeddings=emb, multimask_output=multimask, **kwargs)
        logits = out.pred_masks[0].float()  # (B, M, h, w)
        iou = out.iou_scores[0].float()  # (B, M)
        assert logits.shape[:2] == iou.shape and logits.shape[0] == b, (logits.shape, iou.shape, b)
        return logits, iou

    # ------------------------------------------------------------------ public
    records_calls = True
    """Each box prompt is recorded into the active QueryAccounting (see realm.models._accounting)."""

    def segment(
        self,
        image: np.ndarray,
        box_xyxy: BoxXYXY,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> BoxMask:
        """Mask (H, W) bool in original pixels for one XYXY box prompt (pixels of ``image``); ``context``
        (ground truth, for simulated models) is ignored."""
        return self.segment_boxes(image, [box_xyxy], image_key=image_key)[0]

    def segment_boxes(
        self, image: np.ndarray, boxes_xyxy: list[BoxXYXY] | np.ndarray, *, image_key: str | None = None
    ) -> list[BoxMask]:
        """Several box prompts on one image in one decoder call (one encoder call at most)."""
        t0 = time.perf_counter()
        state = self.image_state(image, image_key=image_key)
        boxes = _clean_boxes(boxes_xyxy, state.transform.orig_hw)
        if len(boxes) == 0:
            return []
        logits, iou = self.decode(state, boxes_xyxy=boxes, multimask=self.multimask)
        best = iou.argmax(dim=1)  # (B,)
        rows = torch.arange(len(boxes), device=logits.device)
        full = state.transform.logits_to_orig(logits[rows, best])  # (B, H, W)
        masks = (full > self.mask_threshold).cpu().numpy()
        scores = iou[rows, best].cpu().numpy()
        dt = (time.perf_counter() - t0) / len(boxes)
        h, w = state.transform.orig_hw
        for _ in range(len(boxes)):  # one SAM call per box prompt, into the active QueryAccounting
            record_call("sam", issued=t0, orig_wh=(w, h))
        return [BoxMask(mask=masks[i], score=float(scores[i]), latency_s=dt) for i in range(len(boxes))]


def _cache_key(image: np.ndarray, image_key: str | None) -> str:
    """``image_key`` (qualified by size) when given, else a hash of the pixels and shape."""
    h, w = image.shape[:2]
    if image_key is not None:
        return f"key:{image_key}:{h}x{w}"
    digest = hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16)
    digest.update(repr(image.shape).encode())
    return f"hash:{digest.hexdigest()}"


def _clean_boxes(boxes_xyxy: list[BoxXYXY] | np.ndarray, orig_hw: tuple[int, int]) -> np.ndarray:
    """(B, 4) float32 boxes, corners ordered and clipped to the image; ConfigError on non-finite values."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    if not np.isfinite(boxes).all():
        raise ConfigError(f"box prompt {boxes.tolist()}: coordinates must be finite")
    h, w = orig_hw
    x0, x1 = np.minimum(boxes[:, 0], boxes[:, 2]), np.maximum(boxes[:, 0], boxes[:, 2])
    y0, y1 = np.minimum(boxes[:, 1], boxes[:, 3]), np.maximum(boxes[:, 1], boxes[:, 3])
    out = np.stack([np.clip(x0, 0, w), np.clip(y0, 0, h), np.clip(x1, 0, w), np.clip(y1, 0, h)], axis=1)
    return out.astype(np.float32)
