"""Test helpers: random scenes/cameras and a slow, literal transcription of gsplat's per-pixel CUDA
kernel (``rasterize_to_pixels_3dgs_fwd_kernel``) to compare the fast tiled path against.

gsplat's own ``_torch_impl._rasterize_to_pixels`` cannot run on a CPU (it calls the CUDA
``rasterize_to_indices_in_range`` and needs nerfacc), so this loop plays its role: one Gaussian at
a time, front to back, every pixel in parallel, differentiable by autograd.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from realm.scene import Cameras, GaussianScene
from realm.scene._cameras import look_at


def random_scene(
    n: int, *, seed: int, sh_degree: int = 3, dtype: torch.dtype = torch.float32, spread: float = 1.0
) -> GaussianScene:
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2

    def r(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g, dtype=dtype)

    sh = 0.3 * r(n, k, 3)
    sh[:, 0] = 1.2 * r(n, 3)
    return GaussianScene(
        means=spread * r(n, 3),
        quats=r(n, 4),
        log_scales=-2.2 + 0.5 * r(n, 3),
        opacity_logits=0.5 + 1.5 * r(n),
        sh=sh,
    )


def random_cameras(c: int, *, seed: int, width: int = 64, height: int = 48, dist: float = 3.5) -> Cameras:
    rs = np.random.default_rng(seed)
    mats = []
    for _ in range(c):
        d = rs.normal(size=3)
        d /= np.linalg.norm(d)
        mats.append(look_at(dist * d, rs.normal(scale=0.1, size=3), np.array([0.0, 0.0, 1.0])))
    f = 0.9 * width
    return Cameras(
        world_to_cam=np.stack(mats),
        fx=f,
        fy=f * 1.05,
        cx=width / 2 + 1.3,
        cy=height / 2 - 0.7,
        width=width,
        height=height,
    )


def reference_rasterize(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    *,
    backgrounds: Tensor | None = None,
    tile_size: int = 16,
) -> tuple[Tensor, Tensor]:
    """(C, H, W, D) images and (C, H, W, 1) alphas, gsplat's kernel semantics, pixel-parallel."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # thousands of tiny ops: threads only add waiting on a busy machine
    try:
        return _reference(
            means2d, conics, opacities, colors, radii, depths, width, height, backgrounds, tile_size
        )
    finally:
        torch.set_num_threads(old)


def _reference(means2d, conics, opacities, colors, radii, depths, width, height, backgrounds, tile_size):
    c, n, d = colors.shape
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px = xs.reshape(-1).to(colors.dtype) + 0.5
    py = ys.reshape(-1).to(colors.dtype) + 0.5
    tile_x, tile_y = xs.reshape(-1) // tile_size, ys.reshape(-1) // tile_size
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    images, alphas = [], []
    for ci in range(c):
        vis = (radii[ci] > 0).all(-1)
        ids = torch.nonzero(vis).squeeze(1)
        ids = ids[torch.sort(depths[ci, ids].detach(), stable=True).indices]
        t = torch.ones_like(px)
        out = torch.zeros(px.shape[0], d, dtype=colors.dtype)
        done = torch.zeros_like(px, dtype=torch.bool)
        for g in ids.tolist():
            mx, my = means2d[ci, g, 0], means2d[ci, g, 1]
            rx, ry = float(radii[ci, g, 0]), float(radii[ci, g, 1])
            mxd, myd = float(mx.detach()), float(my.detach())
            x0 = min(max(math.floor((mxd - rx) / tile_size), 0), tw)
            x1 = min(max(math.ceil((mxd + rx) / tile_size), 0), tw)
            y0 = min(max(math.floor((myd - ry) / tile_size), 0), th)
            y1 = min(max(math.ceil((myd + ry) / tile_size), 0), th)
            in_tiles = (tile_x >= x0) & (tile_x < x1) & (tile_y >= y0) & (tile_y < y1)
            a, b, cc = conics[ci, g]
            dx, dy = mx - px, my - py
            sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
            alpha = torch.clamp_max(opacities[ci, g] * torch.exp(-sigma), 0.999)
            use = in_tiles & ~done & (sigma >= 0) & (alpha >= 1.0 / 255.0)
            next_t = t * (1.0 - alpha)
            stop = use & (next_t <= 1e-4)
            done = done | stop
            use = use & ~stop
            out = out + torch.where(use, alpha * t, torch.zeros_like(t))[:, None] * colors[ci, g][None, :]
            t = torch.where(use, next_t, t)
        if backgrounds is not None:
            out = out + t[:, None] * backgrounds[ci][None, :]
        images.append(out.reshape(height, width, d))
        alphas.append((1.0 - t).reshape(height, width, 1))
    return torch.stack(images), torch.stack(alphas)
