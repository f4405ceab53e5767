"""The default (fast) compositing path against the reference walk: the culled tile lists keep every
pair that contributes, and images, alphas and gradients agree up to float rounding."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from _render_ref import random_cameras, random_scene
from torch.testing import assert_close

from realm.render import project_gaussians
from realm.render._fast_raster import bin_gaussians_culled
from realm.render._projection import ALPHA_THRESHOLD
from realm.render._rasterize import RasterConfig, bin_gaussians, rasterize


def _scene_and_projection(
    seed: int, *, n: int = 300, c: int = 2, w: int = 53, h: int = 37, opacity_shift: float = 0.0, **kw
):
    scene = random_scene(n, seed=seed, **kw)
    # elongated, rotated Gaussians: their bounding boxes hold many tiles they do not reach
    scene.log_scales[:, 0] += 1.2
    scene.opacity_logits += opacity_shift
    cams = random_cameras(c, seed=seed + 1, width=w, height=h)
    mats = [x.to(scene.means.dtype) for x in (cams.viewmats(), cams.Ks())]
    return scene, project_gaussians(scene.means, scene.quats, scene.scales, scene.opacities, *mats, w, h)


def _pairs(bins) -> set[tuple[int, int]]:
    tiles = torch.repeat_interleave(torch.arange(bins.tile_counts.numel()), bins.tile_counts)
    return set(zip(tiles.tolist(), bins.flat_ids.tolist(), strict=True))


@pytest.mark.parametrize("tile_size", [8, 16])
def test_culled_pairs_reach_no_pixel_of_their_tile(tile_size: int) -> None:
    """Every pair the culled binning drops has alpha < 1/255 at every pixel centre of its tile (checked
    pixel by pixel); the kept pairs keep their front-to-back order."""
    w, h = 53, 37
    _, p = _scene_and_projection(3, w=w, h=h)
    full = bin_gaussians(p.means2d, p.radii, p.depths, w, h, tile_size)
    culled = bin_gaussians_culled(p.means2d, p.conics, p.opacities, p.radii, p.depths, w, h, tile_size)
    kept, every = _pairs(culled), _pairs(full)
    dropped = sorted(every - kept)
    assert kept <= every and len(dropped) > 0.1 * len(every)  # culling has work to do here
    tw, th = full.tiles_w, full.tiles_h
    means, conics, opac = p.means2d.reshape(-1, 2), p.conics.reshape(-1, 3), p.opacities.reshape(-1)
    ar = torch.arange(tile_size, dtype=means.dtype) + 0.5
    for tile, g in dropped:
        local = tile % (tw * th)
        px = (local % tw) * tile_size + ar
        py = (local // tw) * tile_size + ar
        dx, dy = means[g, 0] - px[None, :], means[g, 1] - py[:, None]
        a, b, c = conics[g]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        assert float((opac[g] * torch.exp(-sigma)).max()) < ALPHA_THRESHOLD, (tile, g)
    for t in range(full.tile_counts.numel()):
        ours = culled.flat_ids[culled.tile_starts[t] : culled.tile_starts[t] + culled.tile_counts[t]]
        ref = full.flat_ids[full.tile_starts[t] : full.tile_starts[t] + full.tile_counts[t]]
        assert torch.equal(ours, ref[torch.isin(ref, ours)]), t


def _grads(cfg: RasterConfig, leaves, p, weights, w: int, h: int):
    for x in leaves:
        x.grad = None
    img, alpha = rasterize(*leaves[:4], p.radii, p.depths, w, h, backgrounds=leaves[4], cfg=cfg)
    ((img * weights[0]).sum() + (alpha * weights[1]).sum()).backward()
    return [img.detach(), alpha.detach()] + [x.grad.clone() for x in leaves]


@pytest.mark.parametrize(
    ("channels", "dtype", "tile_size", "segment", "chunk", "opacity_shift"),
    [
        (3, torch.float32, 16, 16, 1 << 21, 0.0),
        (4, torch.float32, 8, 5, 4096, 3.0),
        (5, torch.float32, 8, 32, 1 << 19, 1.0),
        (2, torch.float64, 16, 3, 4096, 3.0),
    ],
)
def test_fast_path_matches_reference_walk(
    channels: int, dtype: torch.dtype, tile_size: int, segment: int, chunk: int, opacity_shift: float
) -> None:
    """Images, alphas and gradients of every input, fast vs reference, on random scenes with early
    termination (opacity_shift makes Gaussians nearly opaque), segment and chunk boundaries."""
    w, h = 53, 37
    scene, p = _scene_and_projection(channels, w=w, h=h, dtype=dtype, opacity_shift=opacity_shift)
    g = torch.Generator().manual_seed(channels)
    leaves = [
        p.means2d.detach().requires_grad_(),
        p.conics.detach().requires_grad_(),
        p.opacities.detach().requires_grad_(),
        torch.rand(2, scene.num_gaussians, channels, generator=g, dtype=dtype).requires_grad_(),
        torch.rand(2, channels, generator=g, dtype=dtype).requires_grad_(),
    ]
    weights = (
        torch.randn(2, h, w, channels, generator=g, dtype=dtype),
        torch.randn(2, h, w, 1, generator=g, dtype=dtype),
    )
    fast = RasterConfig(tile_size=tile_size, segment=segment, chunk_elements=chunk)
    got = _grads(fast, leaves, p, weights, w, h)
    want = _grads(replace(fast, fast=False), leaves, p, weights, w, h)
    if opacity_shift >= 3.0:
        assert (want[1] > 1 - 2e-4).float().mean() > 0.02  # early termination is exercised
    # the same contributions in the same order: only the grouping of the sums (colours; the backward
    # pass's suffix sums, total - prefix, which cancel) differs, so images agree to a few float32 ulps
    # and gradients (relative to their largest entry) to 1e-5
    f32 = dtype == torch.float32
    names = ["image", "alpha", "means2d", "conics", "opacities", "colors", "backgrounds"]
    for i, (name, a, b) in enumerate(zip(names, got, want, strict=True)):
        tol = dict(atol=1e-6 if i < 2 else 1e-5, rtol=1e-5) if f32 else dict(atol=1e-12, rtol=1e-10)
        scale = max(b.abs().max().item(), 1.0)
        assert_close(a / scale, b / scale, **tol, msg=lambda m, n=name: f"{n}: {m}")


def test_fast_path_edge_cases() -> None:
    """No visible Gaussian, a single pixel row, and many cameras: same as the reference."""
    _, p = _scene_and_projection(11, c=3, w=17, h=1)
    cols = torch.rand(3, 300, 3)
    for radii in (p.radii, torch.zeros_like(p.radii)):
        a = rasterize(p.means2d, p.conics, p.opacities, cols, radii, p.depths, 17, 1)
        b = rasterize(
            p.means2d, p.conics, p.opacities, cols, radii, p.depths, 17, 1, cfg=RasterConfig(fast=False)
        )
        assert_close(a[0], b[0], atol=1e-6, rtol=1e-5)
        assert_close(a[1], b[1], atol=1e-6, rtol=1e-5)
    assert not math.isnan(float(a[0].sum()))
