"""2D mask metrics exactly as Gaussian Grouping's LERF-Mask evaluator (``script/eval_lerf_mask.py``).

What that evaluator does, step by step, and what this module reproduces:

1. Masks are read as 8-bit grey (PIL ``convert("L")``) and a pixel is foreground when its grey level is
   ``> 128`` (:data:`GG_THRESHOLD`).
2. When the prediction's size differs from the ground truth's, the prediction is resized to the ground
   truth size with PIL's nearest-neighbour filter (PIL samples pixel centres, so a 4 -> 2 downscale keeps
   source pixels 1 and 3, not 0 and 2 as ``cv2.INTER_NEAREST`` would); we call PIL itself.
3. IoU = |P and G| / |P or G| over pixels.
4. Boundary of a mask (Cheng et al., "Boundary IoU", 2021): the mask minus its erosion, where the mask is
   first zero-padded by one pixel (so that a mask cut by the image border has a boundary along the
   border), eroded with a 3x3 square kernel ``d = max(1, round(dilation_ratio * sqrt(H^2 + W^2)))``
   times (``dilation_ratio`` = 0.02, :data:`GG_DILATION_RATIO`), and cropped back. Because OpenCV treats
   pixels outside the padded image as neutral for erosion, this equals a plain binary erosion with a
   (2d+1)x(2d+1) square and zeros outside the image; a boundary pixel is a foreground pixel whose
   Chebyshev distance to the nearest background pixel (or to the ring just outside the image) is <= d.
   We compute it with a separable ``scipy.ndimage.minimum_filter`` (tests check it equals the cv2 code).
5. Boundary IoU = |B(P) and B(G)| / |B(P) or B(G)|.
6. Per object: the mean over its (view) records; overall: the mean over objects of those means.

Empty masks. GG divides 0 by 0 when both masks are empty (numpy gives NaN, which then poisons the object's
and the overall mean). We define instead: **both empty -> 1.0** for IoU and for boundary IoU (the
prediction agrees exactly with the ground truth), configurable as ``both_empty``. A non-empty mask always
has a non-empty boundary, so one empty and one non-empty mask gives 0.0 for both metrics, as in GG.
Records whose ground truth is empty can also be dropped at aggregation (``skip_empty_gt=True``).

Missing predictions. GG silently skips (view, object) pairs with no prediction file; :func:`score_views`
counts them as empty predictions by default (``missing="empty"``), or skips them like GG
(``missing="skip"``), or raises (``missing="error"``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

from realm._util import atomic_path, write_bytes_atomic
from realm.errors import ConfigError, SceneFormatError

GG_THRESHOLD = 128
"""Grey level (0-255) a pixel must strictly exceed to be foreground (GG: ``mask > 128``)."""
GG_DILATION_RATIO = 0.02
"""Boundary width as a fraction of the image diagonal (GG / Boundary IoU default)."""
BOTH_EMPTY_SCORE = 1.0
"""Our rule for IoU and boundary IoU when prediction and ground truth are both empty (GG gives NaN)."""

MaskLike = np.ndarray | str | Path
"""A mask array (bool, or uint8 grey levels 0-255) or the path of a mask image."""
MissingPolicy = Literal["empty", "skip", "error"]


@dataclass(frozen=True)
class MetricConfig:
    """How masks are binarised and scored (defaults = Gaussian Grouping's LERF-Mask evaluator)."""

    threshold: int = GG_THRESHOLD
    """uint8 grey level a pixel must strictly exceed to be foreground; bool masks are used as they are."""
    dilation_ratio: float = GG_DILATION_RATIO
    """Boundary width as a fraction of the ground-truth image diagonal (at least one pixel)."""
    both_empty: float = BOTH_EMPTY_SCORE
    """IoU / boundary IoU given when prediction and ground truth are both empty (GG divides 0 by 0)."""


# ---------------------------------------------------------------------------------------------- masks
def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask image as (H, W) uint8 grey levels, as GG does (PIL ``convert("L")``; alpha ignored)."""
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(path, "mask file does not exist")
    try:
        with Image.open(path) as im:
            return np.array(im.convert("L"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise SceneFormatError(path, f"unreadable mask image ({type(e).__name__}: {e})") from None


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write a binary mask atomically as an 8-bit PNG with 0 (background) and 255 (foreground)."""
    m = binarize(mask)
    with atomic_path(path, suffix=".png") as tmp:
        Image.fromarray(m.astype(np.uint8) * 255, mode="L").save(tmp, format="PNG")


def binarize(mask: MaskLike, *, threshold: int = GG_THRESHOLD) -> np.ndarray:
    """(H, W) bool foreground of a mask: bool arrays as they are, uint8 grey levels ``> threshold``.

    Paths are read with :func:`read_mask`. Other dtypes are refused: a 0/1 integer mask or a float
    probability map would silently become empty under GG's ``> 128`` rule.
    """
    if isinstance(mask, str | Path):
        mask = read_mask(mask)
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ConfigError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    if mask.dtype == np.bool_:
        return mask
    if mask.dtype == np.uint8:
        return mask > threshold
    raise ConfigError(
        f"mask dtype {mask.dtype} is ambiguous: pass a bool mask or uint8 grey levels 0-255 (> {threshold} is "
        "foreground)"
    )


def resize_mask(mask: np.ndarray, *, height: int, width: int) -> np.ndarray:
    """(height, width) bool: ``mask`` (h, w) bool resized with PIL's nearest filter (GG's ``resize_mask``;
    the protocol's own rounding, which differs from :func:`realm._io.resize_nearest` at some sizes)."""
    assert mask.dtype == np.bool_ and mask.ndim == 2, (mask.dtype, mask.shape)
    if mask.shape == (height, width):
        return mask
    im = Image.fromarray(mask.astype(np.uint8) * 255, mode="L")
    return np.array(im.resize((int(width), int(height)), resample=Image.Resampling.NEAREST)) > 0


def _pair(pred: MaskLike, gt: MaskLike, threshold: int) -> tuple[np.ndarray, np.ndarray]:
    """Binarise both and bring the prediction to the ground truth's size."""
    g = binarize(gt, threshold=threshold)
    p = resize_mask(binarize(pred, threshold=threshold), height=g.shape[0], width=g.shape[1])
    return p, g


def _iou(a: np.ndarray, b: np.ndarray, both_empty: float) -> float:
    """|a and b| / |a or b| of two bool arrays; ``both_empty`` when both are empty."""
    union = int(np.count_nonzero(a | b))
    return float(both_empty) if union == 0 else int(np.count_nonzero(a & b)) / union


def boundary_width(height: int, width: int, dilation_ratio: float = GG_DILATION_RATIO) -> int:
    """Boundary width d in pixels: ``max(1, round(dilation_ratio * sqrt(H^2 + W^2)))`` (Python rounding)."""
    return max(1, int(round(dilation_ratio * math.sqrt(height**2 + width**2))))


def mask_to_boundary(mask: np.ndarray, dilation_ratio: float = GG_DILATION_RATIO) -> np.ndarray:
    """(H, W) bool inner boundary of (H, W) bool ``mask``: mask minus its zero-padded erosion (see module doc)."""
    mask = np.asarray(mask)
    assert mask.dtype == np.bool_ and mask.ndim == 2, (mask.dtype, mask.shape)
    d = boundary_width(mask.shape[0], mask.shape[1], dilation_ratio)
    eroded = ndimage.minimum_filter(mask.view(np.uint8), size=2 * d + 1, mode="constant", cval=0)
    return mask & (eroded == 0)


def mask_iou(
    pred: MaskLike, gt: MaskLike, *, threshold: int = GG_THRESHOLD, both_empty: float = BOTH_EMPTY_SCORE
) -> float:
    """IoU of prediction and ground truth (prediction resized to the ground truth, nearest)."""
    p, g = _pair(pred, gt, threshold)
    return _iou(p, g, both_empty)


def boundary_iou(
    pred: MaskLike,
    gt: MaskLike,
    *,
    dilation_ratio: float = GG_DILATION_RATIO,
    threshold: int = GG_THRESHOLD,
    both_empty: float = BOTH_EMPTY_SCORE,
) -> float:
    """Boundary IoU: IoU of the two masks' boundary pixel sets (width from the ground-truth size)."""
    p, g = _pair(pred, gt, threshold)
    return _iou(mask_to_boundary(p, dilation_ratio), mask_to_boundary(g, dilation_ratio), both_empty)


# -------------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class ViewScore:
    """The scores of one object in one view."""

    object: str
    """Ground-truth object name."""
    view: str
    """View (image) name."""
    iou: float
    """Mask IoU in [0, 1]."""
    biou: float
    """Boundary IoU in [0, 1]."""
    gt_empty: bool = False
    """Whether the ground-truth mask has no foreground pixel."""
    pred_empty: bool = False
    """Whether the prediction has no foreground pixel (after resizing)."""
    pred_missing: bool = False
    """Whether no prediction was given (scored as an empty prediction)."""


def score_view(
    pred: MaskLike | None, gt: MaskLike, *, obj: str, view: str, config: MetricConfig = MetricConfig()
) -> ViewScore:
    """Score one prediction (None = missing, scored as an empty one) of object ``obj`` in ``view``."""
    g = binarize(gt, threshold=config.threshold)
    p = (
        np.zeros_like(g)
        if pred is None
        else resize_mask(binarize(pred, threshold=config.threshold), height=g.shape[0], width=g.shape[1])
    )
    bp, bg = mask_to_boundary(p, config.dilation_ratio), mask_to_boundary(g, config.dilation_ratio)
    return ViewScore(
        object=obj,
        view=view,
        iou=_iou(p, g, config.both_empty),
        biou=_iou(bp, bg, config.both_empty),
        gt_empty=not g.any(),
        pred_empty=not p.any(),
        pred_missing=pred is None,
    )


def score_views(
    preds: Mapping[tuple[str, str], MaskLike],
    gts: Mapping[tuple[str, str], MaskLike],
    *,
    config: MetricConfig = MetricConfig(),
    missing: MissingPolicy = "empty",
) -> list[ViewScore]:
    """Score every ground-truth (view, object) pair, in the order of ``gts``.

    Args:
        preds: (view, object) -> predicted mask (array or image path). Keys absent from ``gts`` are ignored
            (as GG iterates over the ground truth only).
        gts: (view, object) -> ground-truth mask (array or image path).
        missing: a ground-truth pair without prediction is scored as an empty prediction ("empty"),
            left out as GG does ("skip"), or refused ("error").
    """
    if missing not in ("empty", "skip", "error"):
        raise ConfigError(f"missing={missing!r}: expected 'empty', 'skip' or 'error'")
    out: list[ViewScore] = []
    for (view, obj), gt in gts.items():
        pred = preds.get((view, obj))
        if pred is None:
            if missing == "skip":
                continue
            if missing == "error":
                raise ConfigError(f"no prediction for object {obj!r} in view {view!r}")
        out.append(score_view(pred, gt, obj=obj, view=view, config=config))
    return out


# ---------------------------------------------------------------------------------------- aggregation
@dataclass(frozen=True)
class ObjectScore:
    """One object's scores averaged over its records (views)."""

    object: str
    """Ground-truth object name."""
    miou: float
    """Mean IoU over the object's views."""
    mbiou: float
    """Mean boundary IoU over the object's views."""
    n_views: int
    """Number of records averaged."""


@dataclass(frozen=True)
class EvalTable:
    """Per-object and overall scores (overall = mean over objects of per-object means, as GG)."""

    objects: tuple[ObjectScore, ...]
    """Per-object means, in order of first appearance in the records."""
    miou: float
    """Mean over objects of their mean IoU."""
    mbiou: float
    """Mean over objects of their mean boundary IoU."""
    records: tuple[ViewScore, ...]
    """The per-view records that were averaged."""

    @property
    def n_views(self) -> int:
        """Number of per-view records averaged."""
        return len(self.records)

    def object(self, name: str) -> ObjectScore:
        for o in self.objects:
            if o.object == name:
                return o
        raise KeyError(name)

    def to_dict(self) -> dict:
        """Plain JSON-ready data: ``{"miou", "mbiou", "n_objects", "n_views", "objects", "records"}``."""
        return {
            "miou": self.miou,
            "mbiou": self.mbiou,
            "n_objects": len(self.objects),
            "n_views": self.n_views,
            "objects": [asdict(o) for o in self.objects],
            "records": [asdict(r) for r in self.records],
        }

    @staticmethod
    def from_dict(d: Mapping) -> EvalTable:
        return EvalTable(
            objects=tuple(ObjectScore(**o) for o in d["objects"]),
            miou=float(d["miou"]),
            mbiou=float(d["mbiou"]),
            records=tuple(ViewScore(**r) for r in d["records"]),
        )

    def to_json(self, path: str | Path | None = None) -> str:
        """The table as JSON text; also written atomically to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        if path is not None:
            write_bytes_atomic(path, text.encode())
        return text

    def to_markdown(self, *, title: str = "object", digits: int = 1) -> str:
        """A Markdown table of per-object and mean mIoU / mBIoU in percent."""

        def pct(v: float) -> str:
            return f"{100.0 * v:.{digits}f}"

        lines = [f"| {title} | views | mIoU | mBIoU |", "| --- | ---: | ---: | ---: |"]
        for o in self.objects:
            name = o.object.replace("|", "\\|")
            lines.append(f"| {name} | {o.n_views} | {pct(o.miou)} | {pct(o.mbiou)} |")
        lines.append(f"| **mean** | {self.n_views} | **{pct(self.miou)}** | **{pct(self.mbiou)}** |")
        return "\n".join(lines) + "\n"


def aggregate(records: Iterable[ViewScore], *, skip_empty_gt: bool = False) -> EvalTable:
    """Average records per object over its views, then over objects (GG's mIoU / mBIoU).

    ``skip_empty_gt`` drops records whose ground truth is empty before averaging (an object with no
    record left is dropped). Raises :class:`ConfigError` when nothing is left to average.
    """
    kept = tuple(r for r in records if not (skip_empty_gt and r.gt_empty))
    by_object: dict[str, list[ViewScore]] = {}
    for r in kept:
        by_object.setdefault(r.object, []).append(r)
    if not by_object:
        raise ConfigError("no per-view records to aggregate")
    objects = tuple(
        ObjectScore(
            object=name,
            miou=float(np.mean([r.iou for r in rs])),
            mbiou=float(np.mean([r.biou for r in rs])),
            n_views=len(rs),
        )
        for name, rs in by_object.items()
    )
    return EvalTable(
        objects=objects,
        miou=float(np.mean([o.miou for o in objects])),
        mbiou=float(np.mean([o.mbiou for o in objects])),
        records=kept,
    )
