"""Removal: delete the target's Gaussians, optionally with the strays around it."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from realm.edit._result import EditResult, base_record, check_mask, config_dict
from realm.scene import GaussianScene


@dataclass(frozen=True)
class CleanupConfig:
    """Which stray Gaussians around a removed object go with it.

    A stray must lie inside the convex hull of the target's Gaussian centres (dilated). With per-Gaussian ``labels`` it must
    also belong to no other instance (label equal to the target's main label or ``unlabelled``);
    without labels it must be a floater (faint or tiny).
    """

    hull_dilation: float = 0.1
    """Relative growth of the target's convex hull about its centroid before testing (0.1 = +10 %)."""
    hull_outlier_percentile: float = 98.0
    """Target Gaussians farther from the target's median than this percentile of distances are left
    out of the hull, so a few mis-selected far-away Gaussians do not inflate it."""
    floater_max_opacity: float = 0.2
    """Without labels: a Gaussian with opacity below this counts as a floater."""
    floater_max_scale_frac: float = 0.01
    """Without labels: a Gaussian whose largest std is below this fraction of the target's bounding-box
    diagonal counts as a floater."""
    spatial_core: bool = True
    """The hull is built from the target's spatial core only (``realm.agent._robust.spatial_core``):
    floaters the target mask picked up far from the object do not stretch the hull over its neighbours."""
    unlabelled: int = -1
    """With labels: the label value meaning 'no instance' (such Gaussians are free to go)."""


def stray_mask(
    scene: GaussianScene, mask: Tensor, *, cfg: CleanupConfig = CleanupConfig(), labels: Tensor | None = None
) -> Tensor:
    """(N,) bool: non-target Gaussians that the clean-up would remove (see :class:`CleanupConfig`)."""
    from scipy.spatial import ConvexHull, QhullError

    mask = check_mask(scene, mask)
    pts = _hull_points(scene, mask, cfg)  # (M, 3)
    out = torch.zeros(len(scene), dtype=torch.bool)
    if len(pts) < 4:
        return out.to(scene.device)
    med = np.median(pts, 0)
    dist = np.linalg.norm(pts - med, axis=1)
    core = pts[dist <= np.percentile(dist, cfg.hull_outlier_percentile)]
    if len(core) < 4:
        core = pts
    centroid = core.mean(0)
    hull_pts = centroid + (core - centroid) * (1.0 + cfg.hull_dilation)
    try:
        planes = ConvexHull(hull_pts, qhull_options="QJ").equations  # (F, 4): n . x + d <= 0 inside
    except (QhullError, ValueError):
        return out.to(scene.device)
    lo, hi = hull_pts.min(0), hull_pts.max(0)
    means = scene.means.detach().cpu().double().numpy()
    cand = np.flatnonzero(~mask.cpu().numpy() & np.all((means >= lo) & (means <= hi), axis=1))
    if len(cand) == 0:
        return out.to(scene.device)
    inside = cand[_inside_hull(means[cand], planes)]
    if labels is not None:
        lab = torch.as_tensor(labels).reshape(len(scene), -1)[:, 0].cpu()
        target_label = int(torch.mode(lab[mask.cpu()]).values)
        li = lab[inside].numpy()
        inside = inside[(li == target_label) | (li == cfg.unlabelled)]
    else:
        diag = float(np.linalg.norm(core.max(0) - core.min(0)))
        op = scene.opacities.detach().cpu().numpy()[inside]
        smax = scene.scales.detach().cpu().numpy()[inside].max(1)
        inside = inside[(op < cfg.floater_max_opacity) | (smax < cfg.floater_max_scale_frac * diag)]
    out[torch.from_numpy(inside)] = True
    return out.to(scene.device)


def _hull_points(scene: GaussianScene, mask: Tensor, cfg: CleanupConfig) -> np.ndarray:
    """(M, 3) float64 centres the hull is built from: the target's, or its spatial core's."""
    means = scene.means.detach().cpu().double().numpy()
    m = mask.cpu().numpy()
    if cfg.spatial_core:
        from realm.agent import spatial_core

        core = spatial_core(means, m)
        m = core if core.any() else m
    return means[m]


def _inside_hull(points: np.ndarray, planes: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    """(M,) bool: points (M, 3) on the inner side of every hull plane (F, 4)."""
    out = np.empty(len(points), bool)
    for i in range(0, len(points), chunk):
        p = points[i : i + chunk]
        out[i : i + chunk] = (p @ planes[:, :3].T + planes[:, 3] <= 1e-12).all(1)
    return out


def remove(
    scene: GaussianScene,
    mask: Tensor,
    *,
    cleanup: bool = False,
    cleanup_cfg: CleanupConfig = CleanupConfig(),
    labels: Tensor | None = None,
) -> EditResult:
    """Delete the target's Gaussians (and, with ``cleanup``, the strays around it).

    Every other Gaussian is kept bit-identical and in its original order.
    ``labels``: optional (N,) per-Gaussian instance labels protecting other instances during clean-up.
    """
    t0 = time.perf_counter()
    mask = check_mask(scene, mask)
    strays = stray_mask(scene, mask, cfg=cleanup_cfg, labels=labels) if cleanup else torch.zeros_like(mask)
    gone = mask | strays
    keep_idx = torch.nonzero(~gone).squeeze(1)
    out = scene.subset(keep_idx)
    record = base_record("remove", scene, mask)
    record.update(
        parameters={
            "cleanup": cleanup,
            "cleanup_cfg": config_dict(cleanup_cfg),
            "labels": labels is not None,
        },
        removed_count=int(gone.sum()),
        removed_strays=int(strays.sum()),
        added_count=0,
        modified_count=0,
        num_gaussians_after=len(out),
        timings_s={"edit": time.perf_counter() - t0},
    )
    return EditResult(
        scene=out,
        record=record,
        source_index=keep_idx.cpu(),
        modified=torch.zeros(len(out), dtype=torch.bool),
    )
