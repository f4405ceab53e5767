"""Simulated per-view instance masks (what SAM "segment everything" would give), from ground truth.

Stands in for a real automatic mask generator when training the identity field on synthetic scenes.
Errors follow a documented, seeded error model (docs/SIMULATED_MODELS.md); the result for one view is a
pure function of ``(gt_ids, seed, view_key, cfg)``.

Pipeline, in this order, on the (H, W) ground-truth id map (0 = empty):

1. **merge** -- every pair of instances that share a boundary in this view (4-neighbour pixel
   adjacency) is merged with probability ``merge_rate`` (union-find, so chains merge transitively);
2. **split** -- every segment (after merging) of at least ``split_min_area_px`` pixels is cut in two,
   with probability ``split_rate``, by a line through its centroid at a uniformly random angle;
3. **boundary** -- every segment is eroded or dilated (sign 50/50) by a uniform integer radius in
   ``[boundary_px_min, boundary_px_max]``; a segment keeps its own pixels unless it erodes, and a
   dilating segment only claims empty pixels and eroded rims (dilating segments claim in a random order);
4. **drop** -- 4-connected regions smaller than ``min_region_px`` pixels are set to 0;
5. **shuffle** -- surviving segments get the ids 1..M in a random order.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields

import numpy as np
from scipy import ndimage

from realm._util import bounded, check_bounds, rng
from realm.errors import ConfigError
from realm.models import InstanceMasks


@dataclass(frozen=True)
class SimMaskConfig:
    """Error model of :func:`simulate_instance_masks` (all rates are per view)."""

    merge_rate: float = bounded(0.1, ge=0.0, le=1.0)
    """Probability that two instances sharing a boundary in the view are merged into one mask."""
    split_rate: float = bounded(0.1, ge=0.0, le=1.0)
    """Probability that a segment of at least ``split_min_area_px`` pixels is split in two."""
    split_min_area_px: int = bounded(400, ge=2)
    """Segments smaller than this many pixels are never split."""
    boundary_px_min: int = 1
    """Smallest erosion/dilation radius (pixels) applied to every segment."""
    boundary_px_max: int = 3
    """Largest erosion/dilation radius (pixels) applied to every segment."""
    min_region_px: int = bounded(30, ge=0)
    """4-connected regions with fewer pixels than this are dropped (set to 0)."""

    def __post_init__(self) -> None:
        check_bounds(self)
        if not 0 <= self.boundary_px_min <= self.boundary_px_max:
            raise ConfigError(
                f"SimMaskConfig.boundary_px_min={self.boundary_px_min!r}, boundary_px_max="
                f"{self.boundary_px_max!r}: need 0 <= min <= max"
            )


@dataclass(frozen=True)
class SimMaskLog:
    """What :func:`simulate_instance_masks_with_log` did to one view (for tests and reports)."""

    adjacent_pairs: tuple[tuple[int, int], ...]
    """GT id pairs (a < b) that share a boundary in the view."""
    merged_pairs: tuple[tuple[int, int], ...]
    """The subset of ``adjacent_pairs`` drawn for merging."""
    split_candidates: tuple[int, ...]
    """Segments (named by their smallest GT id) large enough to be split."""
    split: tuple[int, ...]
    """The subset of ``split_candidates`` that were split."""
    radii: dict[int, int] = field(default_factory=dict)
    """Signed boundary radius per segment (positive = dilated, negative = eroded), keyed like ``split``."""
    dropped_px: int = 0
    """Pixels set to 0 because their region was smaller than ``min_region_px``."""
    id_of_segment: dict[int, int] = field(default_factory=dict)
    """Output id of each surviving segment (keyed by its smallest GT id; split halves share the key,
    the second half is keyed by the negated GT id)."""


def seeded_rng(seed: int, *parts: str) -> np.random.Generator:
    """A generator that depends only on ``seed`` and the strings ``parts`` (never on call order or threads).

    The parts are hashed (BLAKE2b, 64 bits) into the seed of :func:`realm._util.rng`.
    """
    digest = hashlib.blake2b("\x1f".join((str(int(seed)), *parts)).encode(), digest_size=8).digest()
    return rng(int.from_bytes(digest, "little"))


def adjacent_pairs(ids: np.ndarray) -> list[tuple[int, int]]:
    """Sorted pairs (a, b), 0 < a < b, of ids whose pixels touch (4-neighbourhood) in ``ids`` (H, W)."""
    assert ids.ndim == 2, ids.shape
    pairs = []
    for a, b in ((ids[:, :-1], ids[:, 1:]), (ids[:-1, :], ids[1:, :])):
        m = (a != b) & (a > 0) & (b > 0)
        if m.any():
            lo = np.minimum(a[m], b[m]).astype(np.int64)
            hi = np.maximum(a[m], b[m]).astype(np.int64)
            pairs.append(np.stack([lo, hi], 1))
    if not pairs:
        return []
    uniq = np.unique(np.concatenate(pairs), axis=0)
    return [(int(a), int(b)) for a, b in uniq]


def _find(parent: dict[int, int], x: int) -> int:
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


def disc(r: int) -> np.ndarray:
    """(2r+1, 2r+1) bool Euclidean disc structuring element of radius ``r`` pixels."""
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return (xx * xx + yy * yy) <= r * r


def simulate_instance_masks_with_log(
    gt_ids: np.ndarray, *, seed: int, view_key: str, cfg: SimMaskConfig = SimMaskConfig()
) -> tuple[np.ndarray, SimMaskLog]:
    """:func:`simulate_instance_masks` plus a :class:`SimMaskLog` of the errors it drew."""
    gt_ids = np.asarray(gt_ids)
    if gt_ids.ndim != 2 or not np.issubdtype(gt_ids.dtype, np.integer):
        raise ConfigError(
            f"view {view_key!r}: gt_ids must be a (H, W) integer array, got {gt_ids.dtype} {gt_ids.shape}"
        )
    H, W = gt_ids.shape
    g = seeded_rng(seed, "instance-masks", view_key)
    gt = np.where(gt_ids > 0, gt_ids, 0).astype(np.int64)
    K = int(gt.max(initial=0))
    present = np.flatnonzero(np.bincount(gt.ravel(), minlength=K + 1)[1:]) + 1
    # Segments are keyed by a signed key: k = smallest GT id of the segment, -k = second half of a split
    # segment k. In label maps a key is stored non-negative: k, and K + k for -k.

    def enc(key: int) -> int:
        return key if key > 0 else K - key

    def dec(label: int) -> int:
        return label if label <= K else K - label

    # 1. merge adjacent pairs (one uniform per pair, in sorted order).
    pairs = adjacent_pairs(gt)
    u_merge = g.random(len(pairs))
    parent = {int(i): int(i) for i in present}
    merged = []
    for (a, b), u in zip(pairs, u_merge, strict=True):
        if u < cfg.merge_rate:
            merged.append((a, b))
            ra, rb = _find(parent, a), _find(parent, b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    lut = np.zeros(K + 1, np.int64)
    for i in parent:
        lut[i] = _find(parent, i)
    seg = lut[gt]  # (H, W) segment label = smallest GT id of the merged group, 0 = empty

    # 2. split large segments along a random line through the centroid.
    keys = sorted({int(v) for v in lut[present]})
    areas = np.bincount(seg.ravel(), minlength=K + 1)
    u_split = g.random(len(keys))
    angles = g.uniform(0.0, np.pi, len(keys))
    candidates, split = [], []
    objs = ndimage.find_objects(seg)
    for k, u, th in zip(keys, u_split, angles, strict=True):
        if areas[k] < cfg.split_min_area_px:
            continue
        candidates.append(k)
        if u >= cfg.split_rate:
            continue
        sl = objs[k - 1]
        ys, xs = np.nonzero(seg[sl] == k)
        ys = ys + sl[0].start
        xs = xs + sl[1].start
        side = (xs + 0.5 - (xs + 0.5).mean()) * np.cos(th) + (ys + 0.5 - (ys + 0.5).mean()) * np.sin(th) > 0
        if side.all() or not side.any():
            continue
        seg[ys[side], xs[side]] = enc(-k)
        split.append(k)

    # 3. boundary: erode/dilate every segment.
    labels = np.flatnonzero(np.bincount(seg.ravel(), minlength=2 * K + 1)[1:]) + 1
    seg_keys = sorted(dec(int(e)) for e in labels)
    r_mag = g.integers(cfg.boundary_px_min, cfg.boundary_px_max + 1, len(seg_keys))
    r_sign = np.where(g.random(len(seg_keys)) < 0.5, -1, 1)
    claim_order = g.permutation(len(seg_keys))
    radii = {k: int(m * s) for k, m, s in zip(seg_keys, r_mag, r_sign, strict=True)}
    out = seg.copy()
    pad = cfg.boundary_px_max + 1
    objs = ndimage.find_objects(seg)
    boxes = {}
    for k in seg_keys:
        sl = objs[enc(k) - 1]
        boxes[k] = (
            max(sl[0].start - 2 * pad, 0),
            min(sl[0].stop + 2 * pad, H),
            max(sl[1].start - 2 * pad, 0),
            min(sl[1].stop + 2 * pad, W),
        )
    # Erosion first: a segment loses its rim (the image border does not erode).
    for k in seg_keys:
        r = radii[k]
        if r >= 0:
            continue
        y0, y1, x0, x1 = boxes[k]
        m = seg[y0:y1, x0:x1] == enc(k)
        kept = ndimage.binary_erosion(m, structure=disc(-r), border_value=1)
        sub = out[y0:y1, x0:x1]
        sub[m & ~kept] = 0
    # Dilation: claims empty pixels and eroded rims, in a random order.
    claimable = out == 0
    for idx in claim_order:
        k = seg_keys[idx]
        r = radii[k]
        if r <= 0:
            continue
        y0, y1, x0, x1 = boxes[k]
        m = seg[y0:y1, x0:x1] == enc(k)
        grown = ndimage.binary_dilation(m, structure=disc(r))
        cl = claimable[y0:y1, x0:x1]
        take = grown & cl
        out[y0:y1, x0:x1][take] = enc(k)
        cl[take] = False

    # 4. drop tiny 4-connected regions.
    dropped = 0
    if cfg.min_region_px > 0:
        for k in seg_keys:
            y0, y1, x0, x1 = boxes[k]  # padded by twice the largest radius: holds the grown segment
            sub = out[y0:y1, x0:x1]
            m = sub == enc(k)
            if not m.any():
                continue
            lab, n = ndimage.label(m)
            sizes = np.bincount(lab.ravel(), minlength=n + 1)
            small = sizes < cfg.min_region_px
            small[0] = False
            if small.any():
                kill = small[lab]
                dropped += int(kill.sum())
                sub[kill] = 0

    # 5. shuffle ids: surviving segments -> random permutation of 1..M.
    alive_labels = np.flatnonzero(np.bincount(out.ravel(), minlength=2 * K + 1)[1:]) + 1
    alive = sorted(dec(int(e)) for e in alive_labels)
    perm = g.permutation(len(alive)) + 1
    id_of = {k: int(p) for k, p in zip(alive, perm, strict=True)}
    final_lut = np.zeros(2 * K + 1, np.int32)
    for k, p in id_of.items():
        final_lut[enc(k)] = p
    final = final_lut[out]
    log = SimMaskLog(
        adjacent_pairs=tuple(pairs),
        merged_pairs=tuple(merged),
        split_candidates=tuple(candidates),
        split=tuple(split),
        radii=radii,
        dropped_px=dropped,
        id_of_segment=id_of,
    )
    return final, log


def simulate_instance_masks(
    gt_ids: np.ndarray, *, seed: int, view_key: str, cfg: SimMaskConfig = SimMaskConfig()
) -> np.ndarray:
    """Simulated automatic instance masks of one view: (H, W) int32, 0 = no mask, ids 1..M arbitrary.

    ``gt_ids``: (H, W) integer ground-truth instance ids of the view (0 = empty). Deterministic in
    ``(gt_ids, seed, view_key, cfg)``; see the module docstring / docs/SIMULATED_MODELS.md for the
    error model.
    """
    return simulate_instance_masks_with_log(gt_ids, seed=seed, view_key=view_key, cfg=cfg)[0]


IdMapSource = np.ndarray | Callable[[], np.ndarray]


class SimulatedMaskSource:
    """Per-view simulated instance masks for identity-field training.

    ``gt_id_maps`` maps view (camera) name -> its (H, W) GT id map, or a zero-argument callable that
    returns it (loaded lazily on each use). Iterating yields one
    :class:`~realm.models._types.InstanceMasks` ``(view, ids, associated=False)`` per view, in the
    mapping's order; the masks of a view are the same on every pass.
    """

    name: str

    def __init__(
        self, gt_id_maps: Mapping[str, IdMapSource], *, seed: int = 0, cfg: SimMaskConfig = SimMaskConfig()
    ):
        self._maps = dict(gt_id_maps)
        self.seed = int(seed)
        self.cfg = cfg
        changed = [
            f"{f.name}={getattr(cfg, f.name)}"
            for f in fields(SimMaskConfig)
            if getattr(cfg, f.name) != getattr(SimMaskConfig(), f.name)
        ]
        self.name = f"simulated-masks({','.join([f'seed={self.seed}', *changed])})"

    @property
    def views(self) -> list[str]:
        return list(self._maps)

    def __len__(self) -> int:
        return len(self._maps)

    def __getitem__(self, view: str) -> InstanceMasks:
        src = self._maps[view]
        gt = src() if callable(src) else src
        ids = simulate_instance_masks(gt, seed=self.seed, view_key=view, cfg=self.cfg)
        return InstanceMasks(view=view, ids=ids, associated=False)

    def __iter__(self) -> Iterator[InstanceMasks]:
        for view in self._maps:
            yield self[view]
