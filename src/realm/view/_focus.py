"""Where the viewer looks after a query: the camera in which the answer is seen best."""

from __future__ import annotations

import numpy as np
import torch

from realm.scene import Cameras, GaussianScene


@torch.no_grad()
def best_view(
    scene: GaussianScene,
    cameras: Cameras,
    mask3d: np.ndarray | torch.Tensor,
    *,
    grid: int = 64,
    near: float = 0.01,
    shortlist: int = 16,
    chunk: int = 16,
) -> int | None:
    """Index of the camera of ``cameras`` in which the Gaussians of ``mask3d`` ((N,) bool) cover the
    largest share of the frame, occlusion included; None when no camera shows any of them.

    Each frame is divided into cells (``grid`` along its longer side); a cell shows the answer when the
    nearest Gaussian centre projecting into it is one of the mask's (a depth test of the centres, no
    rasterisation). Only the ``shortlist`` cameras in which the mask's centres alone would cover most of
    the frame are tested (0: every camera). Ties go to the first camera."""
    from realm.render import project_means

    sel = mask3d if torch.is_tensor(mask3d) else torch.from_numpy(np.asarray(mask3d, bool))
    sel = sel.to(scene.device).reshape(-1)
    if len(cameras) == 0 or not bool(sel.any()):
        return None
    order = _shortlist(scene.subset(torch.nonzero(sel).squeeze(1)), cameras, shortlist, near)
    shares = np.zeros(len(cameras))
    for start in range(0, len(order), chunk):
        pos = order[start : start + chunk]
        cams = cameras[pos]
        uv, z = project_means(scene, cams)  # (C, N, 2), (C, N)
        c = len(cams)
        w = torch.as_tensor(cams.width, device=uv.device, dtype=uv.dtype)[:, None]
        h = torch.as_tensor(cams.height, device=uv.device, dtype=uv.dtype)[:, None]
        cell = grid / torch.maximum(w, h)  # cells per pixel, square cells
        gw, gh = torch.ceil(w * cell).long(), torch.ceil(h * cell).long()
        cx = (uv[..., 0] * cell).floor().long()
        cy = (uv[..., 1] * cell).floor().long()
        ok = (z > near) & (cx >= 0) & (cx < gw) & (cy >= 0) & (cy < gh)
        cam = torch.arange(c, device=uv.device)[:, None].expand_as(cx)
        key = (cam * (grid * grid) + cy * grid + cx)[ok]
        depth = z[ok]
        nearest = torch.full((c * grid * grid,), torch.inf, device=uv.device, dtype=z.dtype)
        nearest.scatter_reduce_(0, key, depth, reduce="amin")
        front = depth <= nearest[key]
        shown = torch.zeros(c * grid * grid, dtype=torch.bool, device=uv.device)
        shown[key[front & sel[None].expand_as(ok)[ok]]] = True
        n_cells = (gw * gh).reshape(-1).to(uv.dtype)
        shares[pos] = (shown.reshape(c, -1).sum(1) / n_cells).cpu().numpy()
    k = int(np.argmax(shares))
    return k if shares[k] > 0 else None


def _shortlist(target: GaussianScene, cameras: Cameras, k: int, near: float) -> list[int]:
    """The ``k`` cameras (ascending indices) in which the target's Gaussian centres would cover most of
    the frame without occlusion (each centre in the frame counts 1 / z^2, as its footprint), or every
    camera with ``k <= 0``."""
    if k <= 0 or len(cameras) <= k:
        return list(range(len(cameras)))
    from realm.render import project_means

    uv, z = project_means(target, cameras)
    w = torch.as_tensor(cameras.width, device=uv.device, dtype=uv.dtype)[:, None]
    h = torch.as_tensor(cameras.height, device=uv.device, dtype=uv.dtype)[:, None]
    f = torch.as_tensor(cameras.fx, device=uv.device, dtype=uv.dtype)[:, None]
    inside = (z > near) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    score = torch.where(inside, (f / z.clamp_min(near)) ** 2, 0.0).sum(1) / (w * h)[:, 0]
    return sorted(torch.topk(score, k).indices.tolist())
