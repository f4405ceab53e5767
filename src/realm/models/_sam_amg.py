"""SAM automatic mask generation ("segment everything") and per-view instance id maps.

The pipeline of segment-anything's ``SamAutomaticMaskGenerator`` (single crop): a regular grid of point
prompts is decoded in batches on ONE cached image embedding, each point giving SAM's 3 candidate masks;
candidates are filtered by predicted IoU and by stability score, de-duplicated by box NMS, and cleaned of
small holes and islands. Box NMS and mask-to-box are implemented here in torch (no torchvision).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from realm._util import bounded, check_bounds
from realm.errors import ConfigError
from realm.models._sam import SamBoxSegmenter
from realm.models._types import InstanceMasks


@dataclass(frozen=True)
class AmgConfig:
    """Options of :class:`SamAutomaticMaskGenerator` (segment-anything's names and defaults)."""

    points_per_side: int = bounded(32, ge=1)
    """Point prompts per image side: the grid has points_per_side**2 points at cell centres."""
    points_per_batch: int = bounded(64, ge=1)
    """Points decoded together (memory: points_per_batch * 3 full-size float masks at a time)."""
    pred_iou_thresh: float = 0.88
    """Keep candidates whose predicted IoU is above this (0 or less: no IoU filter)."""
    stability_score_thresh: float = 0.95
    """Keep candidates whose stability score is at least this (0 or less: no stability filter)."""
    stability_score_offset: float = bounded(1.0, ge=0.0)
    """Logit offset of the stability score: IoU of the masks thresholded at (t + offset) and (t - offset)."""
    box_nms_thresh: float = bounded(0.7, ge=0.0, le=1.0)
    """Box IoU above which the lower-scoring of two candidates is dropped (1.0: no NMS)."""
    min_mask_region_area: int = bounded(100, ge=0)
    """Holes and islands smaller than this many pixels are filled / removed (0: no cleanup)."""
    multimask: bool = True
    """Decode SAM's 3 candidate masks per point (whole, part, sub-part); False: one mask per point."""
    mask_threshold: float | None = None
    """Logit threshold of the masks; None: the segmenter's ``mask_threshold``."""

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class AmgMask:
    """One automatically generated mask, in original-image pixels."""

    mask: np.ndarray
    """(H, W) bool."""
    area: int
    """Pixels in the mask."""
    bbox_xyxy: tuple[float, float, float, float]
    """Tight box of the mask, XYXY continuous pixels (x1 = last column + 1)."""
    predicted_iou: float
    """SAM's predicted IoU of the mask."""
    stability_score: float
    """IoU between the mask thresholded at (t + offset) and at (t - offset)."""
    point_xy: tuple[float, float]
    """The grid point prompt that produced the mask (original pixels)."""


# --------------------------------------------------------------------------- pure helpers


def build_point_grid(n_per_side: int) -> np.ndarray:
    """(n*n, 2) xy points at the cell centres of an n x n grid over [0, 1]^2, row-major (y outer)."""
    assert n_per_side >= 1, n_per_side
    c = (np.arange(n_per_side, dtype=np.float64) + 0.5) / n_per_side
    xs, ys = np.meshgrid(c, c, indexing="xy")
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def stability_score(logits: torch.Tensor, threshold: float, offset: float) -> torch.Tensor:
    """(N, H, W) logits -> (N,) IoU of the masks at ``threshold + offset`` and ``threshold - offset``.

    The high mask is a subset of the low one, so the IoU is |high| / |low|; 0 when the low mask is empty.
    """
    inter = (logits > threshold + offset).flatten(1).sum(1, dtype=torch.int64)
    union = (logits > threshold - offset).flatten(1).sum(1, dtype=torch.int64)
    return torch.where(union > 0, inter.double() / union.clamp(min=1).double(), 0.0).float()


def masks_to_boxes(masks: torch.Tensor) -> torch.Tensor:
    """(N, H, W) bool -> (N, 4) float32 XYXY continuous boxes (x1 = last column + 1); empty masks -> 0s."""
    assert masks.ndim == 3, masks.shape
    n, h, w = masks.shape
    if n == 0:
        return torch.zeros((0, 4), dtype=torch.float32, device=masks.device)
    cols = masks.any(dim=1)  # (N, W)
    rows = masks.any(dim=2)  # (N, H)
    xr = torch.arange(w, device=masks.device)
    yr = torch.arange(h, device=masks.device)
    big_w, big_h = torch.full_like(xr, w), torch.full_like(yr, h)
    x0 = torch.where(cols, xr, big_w).min(dim=1).values
    x1 = torch.where(cols, xr, -1).max(dim=1).values + 1
    y0 = torch.where(rows, yr, big_h).min(dim=1).values
    y1 = torch.where(rows, yr, -1).max(dim=1).values + 1
    boxes = torch.stack([x0, y0, x1, y1], dim=1).float()
    empty = ~cols.any(dim=1)
    boxes[empty] = 0.0
    return boxes


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, 4) x (M, 4) XYXY -> (N, M) IoU; 0 where the union is empty."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), 0.0)


def box_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression: indices of kept boxes, highest score first.

    A box is dropped when its IoU with an already kept, higher-scoring box is ABOVE ``iou_threshold``
    (torchvision's convention). Ties in score keep the lower index first.
    """
    assert boxes.ndim == 2 and boxes.shape[1] == 4, boxes.shape
    assert scores.shape == (boxes.shape[0],), (scores.shape, boxes.shape)
    n = boxes.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    order = torch.argsort(scores.float(), descending=True, stable=True)
    ious = box_iou(boxes[order].double(), boxes[order].double()).cpu().numpy()
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for i in range(n):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= ious[i] > iou_threshold
    return order[torch.as_tensor(keep, dtype=torch.int64, device=order.device)]


def remove_small_regions(
    mask: np.ndarray, area_thresh: int, mode: Literal["holes", "islands"]
) -> tuple[np.ndarray, bool]:
    """Fill holes (``"holes"``) or remove islands (``"islands"``) of fewer than ``area_thresh`` pixels.

    8-connected components. Removing islands never empties a non-empty mask: if every island is small,
    the largest is kept. Returns (new mask, whether anything changed).
    """
    from scipy import ndimage

    assert mask.ndim == 2 and mask.dtype == bool, (mask.shape, mask.dtype)
    if mode not in ("holes", "islands"):
        raise ConfigError(f"remove_small_regions mode {mode!r}: expected 'holes' or 'islands'")
    holes = mode == "holes"
    work = ~mask if holes else mask
    labels, n = ndimage.label(work, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return mask.copy(), False
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]  # (n,) sizes of regions 1..n
    small = np.flatnonzero(sizes < area_thresh) + 1
    if small.size == 0:
        return mask.copy(), False
    if holes:
        out = mask | np.isin(labels, small)
    else:
        keep = np.flatnonzero(sizes >= area_thresh) + 1
        if keep.size == 0:
            keep = np.array([int(np.argmax(sizes)) + 1])
        out = np.isin(labels, keep)
    return out, bool((out != mask).any())


def masks_to_instance_ids(
    masks: Sequence[AmgMask] | np.ndarray,
    *,
    hw: tuple[int, int] | None = None,
    scores: Sequence[float] | np.ndarray | None = None,
    order: Literal["area", "score"] = "area",
    min_visible_area: int = 0,
) -> np.ndarray:
    """Overlapping masks -> one (H, W) int32 id map with no overlap; 0 = no mask.

    ``order="area"``: larger masks are painted first, smaller on top (small parts stay visible);
    ``order="score"``: lower scores first, the best mask on top (``scores`` or each AmgMask's predicted IoU).
    Masks left with fewer than ``min_visible_area`` visible pixels (at least 1) are dropped; ids are
    1..K consecutive in painting order.
    """
    if isinstance(masks, np.ndarray):
        assert masks.ndim == 3, masks.shape
        stack = masks.astype(bool, copy=False)
        iou = None
    else:
        masks = list(masks)
        if not masks:
            if hw is None:
                raise ConfigError("masks_to_instance_ids: no masks and no hw to size the id map")
            return np.zeros(hw, dtype=np.int32)
        stack = np.stack([m.mask for m in masks]).astype(bool, copy=False)
        iou = np.array([m.predicted_iou for m in masks], dtype=np.float64)
    k = stack.shape[0]
    if k == 0:
        if hw is None:
            raise ConfigError("masks_to_instance_ids: no masks and no hw to size the id map")
        return np.zeros(hw, dtype=np.int32)
    if hw is not None and tuple(stack.shape[1:]) != tuple(hw):
        raise ConfigError(f"masks of size {stack.shape[1:]} do not match hw {hw}")
    h, w = stack.shape[1:]
    if order == "area":
        areas = stack.reshape(k, -1).sum(1)
        paint = np.argsort(-areas, kind="stable")
    elif order == "score":
        s = np.asarray(scores, dtype=np.float64) if scores is not None else iou
        if s is None or s.shape != (k,):
            raise ConfigError("order='score' needs one score per mask (scores=..., or AmgMask inputs)")
        paint = np.argsort(s, kind="stable")
    else:
        raise ConfigError(f"order {order!r}: expected 'area' or 'score'")
    raw = np.zeros((h, w), dtype=np.int32)
    for j, i in enumerate(paint, start=1):
        raw[stack[i]] = j
    counts = np.bincount(raw.ravel(), minlength=k + 1)
    survivors = np.flatnonzero(counts[1:] >= max(1, min_visible_area)) + 1
    lut = np.zeros(k + 1, dtype=np.int32)
    lut[survivors] = np.arange(1, survivors.size + 1, dtype=np.int32)
    return lut[raw]


# --------------------------------------------------------------------------- generator


class SamAutomaticMaskGenerator:
    """Segment everything in an image with SAM point-grid prompts (see the module docstring).

    ``segmenter_or_model``: a :class:`SamBoxSegmenter` (its embedding cache is shared) or a model
    directory to load one from. Options are :class:`AmgConfig` fields, given as ``config=`` and/or keywords.
    """

    def __init__(
        self,
        segmenter_or_model: SamBoxSegmenter | str | Path,
        *,
        config: AmgConfig | None = None,
        device: str = "auto",
        **options,
    ):
        if isinstance(segmenter_or_model, str | Path):
            segmenter_or_model = SamBoxSegmenter(segmenter_or_model, device=device)
        self.segmenter = segmenter_or_model
        cfg = config or AmgConfig()
        fields = {f.name for f in dataclasses.fields(AmgConfig)}
        unknown = sorted(set(options) - fields)
        if unknown:
            raise ConfigError(f"unknown AmgConfig option(s) {unknown}; known: {sorted(fields)}")
        self.config = dataclasses.replace(cfg, **options)
        self.name = f"amg:{self.segmenter.name}"

    @property
    def mask_threshold(self) -> float:
        t = self.config.mask_threshold
        return self.segmenter.mask_threshold if t is None else float(t)

    def generate(self, image: np.ndarray, *, image_key: str | None = None) -> list[AmgMask]:
        """All masks of ``image`` (H, W, 3) uint8, highest predicted IoU first."""
        cfg = self.config
        seg = self.segmenter
        thr = self.mask_threshold
        state = seg.image_state(image, image_key=image_key)
        h, w = state.transform.orig_hw
        grid = torch.as_tensor(build_point_grid(cfg.points_per_side) * np.array([w, h]), dtype=torch.float32)

        kept_masks, kept_iou, kept_stab, kept_pts = [], [], [], []
        for start in range(0, grid.shape[0], cfg.points_per_batch):
            pts = grid[start : start + cfg.points_per_batch]  # (B, 2)
            low, iou = seg.decode(state, points_xy=pts[:, None, :], multimask=cfg.multimask)  # (B,M,h,w)
            b, m = iou.shape
            logits = state.transform.logits_to_orig(low).flatten(0, 1)  # (B*M, H, W)
            iou = iou.flatten()
            keep = torch.ones_like(iou, dtype=torch.bool)
            if cfg.pred_iou_thresh > 0:
                keep &= iou > cfg.pred_iou_thresh
            stab = stability_score(logits, thr, cfg.stability_score_offset)
            if cfg.stability_score_thresh > 0:
                keep &= stab >= cfg.stability_score_thresh
            binary = logits > thr
            keep &= binary.flatten(1).any(1)  # an empty mask is never a region
            kept_masks.append(binary[keep])
            kept_iou.append(iou[keep])
            kept_stab.append(stab[keep])
            kept_pts.append(pts.to(iou.device).repeat_interleave(m, dim=0)[keep])
            del logits, binary

        masks = torch.cat(kept_masks)
        iou, stab, pts = torch.cat(kept_iou), torch.cat(kept_stab), torch.cat(kept_pts)
        if masks.shape[0] == 0:
            return []
        boxes = masks_to_boxes(masks)
        keep = box_nms(boxes, iou, cfg.box_nms_thresh)
        masks, iou, stab, pts, boxes = masks[keep], iou[keep], stab[keep], pts[keep], boxes[keep]

        masks_np = masks.cpu().numpy()
        if cfg.min_mask_region_area > 0:
            masks_np, boxes, keep_np = self._clean_regions(masks_np, cfg.min_mask_region_area)
            iou, stab, pts = iou[keep_np], stab[keep_np], pts[keep_np]
        iou_np, stab_np, pts_np, boxes_np = (t.cpu().numpy() for t in (iou, stab, pts, boxes))
        out = [
            AmgMask(
                mask=masks_np[i],
                area=int(masks_np[i].sum()),
                bbox_xyxy=(
                    float(boxes_np[i][0]),
                    float(boxes_np[i][1]),
                    float(boxes_np[i][2]),
                    float(boxes_np[i][3]),
                ),
                predicted_iou=float(iou_np[i]),
                stability_score=float(stab_np[i]),
                point_xy=(float(pts_np[i, 0]), float(pts_np[i, 1])),
            )
            for i in range(masks_np.shape[0])
        ]
        out.sort(key=lambda a: -a.predicted_iou)
        return out

    def _clean_regions(self, masks: np.ndarray, min_area: int) -> tuple[np.ndarray, torch.Tensor, np.ndarray]:
        """Fill small holes, drop small islands, then NMS again preferring masks that did not change
        (segment-anything's ``postprocess_small_regions``). Returns (masks, boxes, kept indices)."""
        cleaned, unchanged = [], []
        for mk in masks:
            mk2, changed_h = remove_small_regions(mk, min_area, "holes")
            mk2, changed_i = remove_small_regions(mk2, min_area, "islands")
            cleaned.append(mk2)
            unchanged.append(not (changed_h or changed_i))
        stack = torch.from_numpy(np.stack(cleaned))
        boxes = masks_to_boxes(stack)
        scores = torch.tensor(unchanged, dtype=torch.float32)
        keep = box_nms(boxes, scores, self.config.box_nms_thresh).numpy()
        keep.sort()  # restore the predicted-IoU order of the survivors
        return stack.numpy()[keep], boxes[keep], keep

    def generate_id_map(
        self,
        image: np.ndarray,
        *,
        image_key: str | None = None,
        order: Literal["area", "score"] = "area",
        min_visible_area: int = 0,
    ) -> np.ndarray:
        """(H, W) int32 non-overlapping instance ids of ``image`` (0 = no mask); see :func:`masks_to_instance_ids`."""
        masks = self.generate(image, image_key=image_key)
        return masks_to_instance_ids(
            masks, hw=tuple(image.shape[:2]), order=order, min_visible_area=min_visible_area
        )


def sam_instance_masks(
    images: Iterable[tuple[str, np.ndarray]],
    *,
    generator: SamAutomaticMaskGenerator,
    order: Literal["area", "score"] = "area",
    min_visible_area: int = 0,
    total: int | None = None,
    progress: bool = True,
) -> Iterator[InstanceMasks]:
    """Mask source: for each ``(view name, (H, W, 3) uint8 image)`` its :class:`InstanceMasks`
    (ids arbitrary per view, ``associated=False``), lazily, with a rich progress bar."""
    from rich.errors import LiveError
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from realm._progress import Progress

    if total is None and hasattr(images, "__len__"):
        total = len(images)  # type: ignore[arg-type]
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    bar = Progress(*columns, disable=not progress)
    try:
        bar.start()
    except LiveError:  # the caller already shows a live display: run without our bar
        bar = Progress(*columns, disable=True)
        bar.start()
    try:
        task = bar.add_task("SAM automatic masks", total=total)
        for name, image in images:
            ids = generator.generate_id_map(image, order=order, min_visible_area=min_visible_area)
            yield InstanceMasks(view=name, ids=ids, associated=False)
            bar.advance(task)
    finally:
        bar.stop()
