"""Initial Gaussians: from the SfM points, or random inside the cameras' common view."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from realm._util import rng
from realm.errors import ConfigError
from realm.scene import SH_C0, Cameras, PointCloud

_SCENE_SCALE_MARGIN = 1.1
"""Scene scale = this times the largest distance of a camera centre from their mean (gsplat's)."""
_KNN = 3
"""Initial scales use the mean distance to this many nearest neighbours."""
_KNN_CHUNK = 4096
"""Points per chunk of the brute-force nearest-neighbour search."""
_RANDOM_INIT_ROUNDS = 8
"""Random init draws at most this many batches of candidates before giving up."""
_MIN_DIST = 1e-7
"""Floor of the nearest-neighbour distance (duplicate SfM points)."""


def scene_scale(cameras: Cameras) -> float:
    """The scene's size from its cameras (gsplat's ``scene_scale``): 1.1 x max distance to their centre."""
    c = cameras.centers
    r = float(np.linalg.norm(c - c.mean(0), axis=1).max()) if len(c) else 0.0
    return _SCENE_SCALE_MARGIN * r if r > 0 else 1.0


def random_points(
    cameras: Cameras, n: int, *, extent: float, min_view_fraction: float, seed: int
) -> np.ndarray:
    """(n, 3) points uniform in the cube of half-side ``extent * scene_scale`` around the cameras' centre,
    kept only where at least ``min_view_fraction`` of the cameras see them (in front, inside the image)."""
    g = rng(seed)
    centre = cameras.centers.mean(0)
    half = extent * scene_scale(cameras)
    w2c, K = cameras.world_to_cam, cameras.K()
    kept: list[np.ndarray] = []
    total = 0
    for _ in range(_RANDOM_INIT_ROUNDS):
        cand = centre + g.uniform(-half, half, size=(4 * n, 3))
        cam = np.einsum("cij,nj->cni", w2c[:, :3, :3], cand) + w2c[:, None, :3, 3]  # (C, P, 3)
        z = cam[..., 2]
        uv = np.einsum("cij,cnj->cni", K[:, :2, :2], cam[..., :2] / np.maximum(z, 1e-9)[..., None])
        uv = uv + K[:, None, :2, 2]
        seen = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 1] >= 0)
        seen &= (uv[..., 0] < cameras.width[:, None]) & (uv[..., 1] < cameras.height[:, None])
        ok = cand[seen.mean(0) >= min_view_fraction]
        kept.append(ok)
        total += len(ok)
        if total >= n:
            break
    pts = np.concatenate(kept)[:n]
    if len(pts) == 0:
        raise ConfigError(
            f"random init: no point in the cube around the cameras is seen by {min_view_fraction:.0%} of them "
            "(lower init_min_view_fraction)"
        )
    return pts


def knn_mean_distance(x: Tensor, k: int = _KNN) -> Tensor:
    """(N,) mean distance of each point of ``x`` (N, 3) to its ``k`` nearest other points (brute force, chunked)."""
    n = x.shape[0]
    k = min(k, n - 1)
    if k < 1:
        return torch.ones(n, dtype=x.dtype, device=x.device)
    out = torch.empty(n, dtype=x.dtype, device=x.device)
    for s in range(0, n, _KNN_CHUNK):
        d = torch.cdist(x[s : s + _KNN_CHUNK], x)  # (B, N)
        out[s : s + _KNN_CHUNK] = d.topk(k + 1, largest=False).values[:, 1:].mean(1)
    return out.clamp_min(_MIN_DIST)


def initial_params(
    cameras: Cameras,
    points: PointCloud | None,
    *,
    init: str,
    num_random: int,
    extent: float,
    min_view_fraction: float,
    init_opacity: float,
    init_scale: float,
    sh_degree: int,
    seed: int,
    device: torch.device,
) -> dict[str, Tensor]:
    """The initial parameters: ``means`` (N, 3), ``scales`` (N, 3, log), ``quats`` (N, 4), ``opacities``
    (N, logits), ``sh0`` (N, 1, 3), ``shN`` (N, K-1, 3); float32 on ``device``."""
    use_sfm = init == "sfm" or (init == "auto" and points is not None and len(points.xyz) > 0)
    if use_sfm:
        if points is None or len(points.xyz) == 0:
            raise ConfigError("init='sfm' but the capture has no SfM points")
        xyz = points.xyz
        rgb = points.rgb.astype(np.float64) / 255.0
    else:
        xyz = random_points(
            cameras, num_random, extent=extent, min_view_fraction=min_view_fraction, seed=seed
        )
        rgb = rng(seed + 1).uniform(size=xyz.shape)
    gen = torch.Generator().manual_seed(seed)
    means = torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32))
    n = means.shape[0]
    dist = knn_mean_distance(means.to(device)).cpu()
    k = (sh_degree + 1) ** 2
    return {
        "means": means.to(device),
        "scales": torch.log(dist * init_scale)[:, None].repeat(1, 3).to(device),
        "quats": torch.rand(n, 4, generator=gen).to(device),
        "opacities": torch.full((n,), math.log(init_opacity / (1 - init_opacity))).to(device),
        "sh0": ((torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)) - 0.5) / SH_C0)[:, None, :].to(
            device
        ),
        "shN": torch.zeros(n, k - 1, 3).to(device),
    }
