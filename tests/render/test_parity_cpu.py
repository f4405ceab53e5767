"""CPU parity of the reference backend with gsplat's own pure-PyTorch helpers and with a literal
per-pixel transcription of gsplat's CUDA compositing kernel (tests/render/_render_ref.py)."""

from __future__ import annotations

import math

import pytest
import torch
from _render_ref import random_cameras, random_scene, reference_rasterize
from torch.testing import assert_close

from realm.render import eval_sh, project_gaussians
from realm.render._rasterize import RasterConfig, bin_gaussians, rasterize

gsplat_impl = pytest.importorskip("gsplat.cuda._torch_impl")


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_matches_gsplat(degree: int) -> None:
    g = torch.Generator().manual_seed(degree)
    dirs = torch.randn(500, 3, generator=g)
    coeffs = torch.randn(500, 16, 3, generator=g)
    ours = eval_sh(degree, dirs, coeffs)
    theirs = gsplat_impl._spherical_harmonics(degree, dirs, coeffs)
    assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # only the first (degree+1)^2 coefficients matter
    coeffs2 = coeffs.clone()
    coeffs2[:, (degree + 1) ** 2 :] = 7.0
    assert_close(eval_sh(degree, dirs, coeffs2), ours)


def _project(scene, cams, **kw):
    w, h = int(cams.width[0]), int(cams.height[0])
    return project_gaussians(
        scene.means, scene.quats, scene.scales, scene.opacities, cams.viewmats(), cams.Ks(), w, h, **kw
    )


def test_projection_matches_gsplat_torch_impl() -> None:
    scene = random_scene(2000, seed=1, spread=1.5)
    cams = random_cameras(3, seed=2, width=80, height=60, dist=3.0)
    ours = _project(scene, cams)
    covars, _ = gsplat_impl._quat_scale_to_covar_preci(scene.quats, scene.scales, compute_preci=False)
    radii, means2d, depths, conics, _ = gsplat_impl._fully_fused_projection(
        scene.means, covars, cams.viewmats(), cams.Ks(), 80, 60, eps2d=0.3
    )
    theirs_valid = (radii > 0).all(-1)
    vis = ours.visible
    assert vis.sum() > 500 and (~vis).sum() > 100  # both culled and visible Gaussians are exercised
    # gsplat's minimal torch impl uses a fixed 3.33-sigma box; the CUDA kernel (which we follow) also
    # culls opacity < 1/255 and shrinks the box to where alpha can reach 1/255: ours is a subset.
    assert not (vis & ~theirs_valid).any()
    assert_close(ours.means2d[vis], means2d[vis], atol=1e-4, rtol=1e-5)
    assert_close(ours.depths[vis], depths[vis])
    assert_close(ours.conics[vis], conics[vis], atol=1e-5, rtol=1e-4)
    # radius: CUDA rule ceil(extend * sqrt(cov2d_ii)), extend = min(3.33, sqrt(2 ln(255 opacity)))
    a, b, c = conics.unbind(-1)
    det = a * c - b * b
    cov_xx, cov_yy = c / det, a / det
    opac = scene.opacities[None].expand_as(a)
    extend = torch.clamp_max(torch.sqrt(2 * torch.log(opac * 255.0)), 3.33)
    expect = torch.stack([torch.ceil(extend * cov_xx.sqrt()), torch.ceil(extend * cov_yy.sqrt())], -1)
    close = (expect[vis] - ours.radii[vis].float()).abs()
    assert (close <= 1).all() and (close == 0).float().mean() > 0.99
    # the extra culls are the faint ones (opacity < 1/255) or those whose tighter box leaves the image
    dropped = theirs_valid & ~vis
    faint = opac < 1 / 255
    m = means2d
    off = (m[..., 0] + expect[..., 0] <= 0) | (m[..., 0] - expect[..., 0] >= 80)
    off |= (m[..., 1] + expect[..., 1] <= 0) | (m[..., 1] - expect[..., 1] >= 60)
    assert (faint | off)[dropped].all()


def test_projection_culls_near_far_and_offscreen() -> None:
    scene = random_scene(500, seed=3, spread=2.0)
    cams = random_cameras(1, seed=4, dist=2.0)
    p = _project(scene, cams, near=1.5, far=2.5)
    assert p.visible.any()
    assert (p.depths[p.visible] >= 1.5).all() and (p.depths[p.visible] <= 2.5).all()
    m, r = p.means2d[p.visible], p.radii[p.visible].float()
    assert ((m[:, 0] + r[:, 0] > 0) & (m[:, 0] - r[:, 0] < 64) & (m[:, 1] + r[:, 1] > 0)).all()


def test_binning_matches_gsplat_isect_tiles() -> None:
    scene = random_scene(120, seed=5)
    cams = random_cameras(2, seed=6, width=70, height=50)
    p = _project(scene, cams)
    bins = bin_gaussians(p.means2d, p.radii, p.depths, 70, 50, 16)
    tiles_per_gauss, isect_ids, flatten_ids = gsplat_impl._isect_tiles(
        p.means2d.detach(), p.radii, p.depths.detach(), 16, bins.tiles_w, bins.tiles_h
    )
    offsets = gsplat_impl._isect_offset_encode(isect_ids, 2, bins.tiles_w, bins.tiles_h).reshape(-1)
    assert flatten_ids.numel() == bins.flat_ids.numel()
    ends = torch.cat([offsets[1:], torch.tensor([flatten_ids.numel()])])
    for t in range(offsets.numel()):
        theirs = flatten_ids[offsets[t] : ends[t]].long()
        ours = bins.flat_ids[bins.tile_starts[t] : bins.tile_starts[t] + bins.tile_counts[t]]
        assert torch.equal(ours, theirs), t


def _grads(fn, leaves, weights):
    for x in leaves:
        x.grad = None
    img, alpha = fn()
    loss = (img * weights[0]).sum() + (alpha * weights[1]).sum()
    loss.backward()
    return [img.detach(), alpha.detach()] + [x.grad.clone() for x in leaves]


@pytest.mark.parametrize(
    ("channels", "dtype", "segment", "opacity_shift"),
    [
        (3, torch.float32, 32, 0.0),
        (4, torch.float32, 5, 3.0),
        (16, torch.float32, 32, 1.0),
        (5, torch.float64, 3, 3.0),
    ],
)
def test_tiled_matches_reference_kernel(
    channels: int, dtype: torch.dtype, segment: int, opacity_shift: float
) -> None:
    """Images, alphas and gradients of every input of the compositing step, including pixels that
    terminate early (opacity_shift makes Gaussians nearly opaque) and segment boundaries."""
    scene = random_scene(300, seed=channels, dtype=dtype)
    scene.opacity_logits += opacity_shift
    cams = random_cameras(2, seed=7, width=53, height=37)
    p = project_gaussians(
        scene.means,
        scene.quats,
        scene.scales,
        scene.opacities,
        cams.viewmats().to(dtype),
        cams.Ks().to(dtype),
        53,
        37,
    )
    g = torch.Generator().manual_seed(11)
    leaves = [
        p.means2d.detach().requires_grad_(),
        p.conics.detach().requires_grad_(),
        p.opacities.detach().requires_grad_(),
        torch.rand(2, 300, channels, generator=g, dtype=dtype).requires_grad_(),
        torch.rand(2, channels, generator=g, dtype=dtype).requires_grad_(),
    ]
    weights = (
        torch.randn(2, 37, 53, channels, generator=g, dtype=dtype),
        torch.randn(2, 37, 53, 1, generator=g, dtype=dtype),
    )
    cfg = RasterConfig(segment=segment, chunk_elements=4096)

    def fast():
        return rasterize(*leaves[:4], p.radii, p.depths, 53, 37, backgrounds=leaves[4], cfg=cfg)

    def ref():
        return reference_rasterize(*leaves[:4], p.radii, p.depths, 53, 37, backgrounds=leaves[4])

    got, want = _grads(fast, leaves, weights), _grads(ref, leaves, weights)
    if opacity_shift >= 3.0:
        assert (want[1] > 1 - 2e-4).float().mean() > 0.02  # early termination is exercised
    tol = dict(atol=2e-5, rtol=2e-4) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-9)
    names = ["image", "alpha", "means2d", "conics", "opacities", "colors", "backgrounds"]
    for name, a, b in zip(names, got, want, strict=True):
        scale = b.abs().max().item()
        assert_close(a / max(scale, 1.0), b / max(scale, 1.0), **tol, msg=lambda m, n=name: f"{n}: {m}")


def test_frozen_geometry_backward_gives_the_same_colour_gradients(monkeypatch) -> None:
    """With the geometry frozen (no gradient asked for means, conics, opacities) the backward pass takes
    its colours-only path; the colour gradients equal those of the full backward pass."""
    import realm.render._rasterize as r

    paths: list[bool] = []
    backward = r.rasterize_backward

    def recording(*args, colors_only=False, **kwargs):
        paths.append(colors_only)
        return backward(*args, colors_only=colors_only, **kwargs)

    monkeypatch.setattr(r, "rasterize_backward", recording)
    scene = random_scene(300, seed=5)
    scene.opacity_logits += 2.0  # early termination is part of the path
    cams = random_cameras(2, seed=6, width=53, height=37)
    p = project_gaussians(
        scene.means, scene.quats, scene.scales, scene.opacities, cams.viewmats(), cams.Ks(), 53, 37
    )
    g = torch.Generator().manual_seed(3)
    weights = (torch.randn(2, 37, 53, 6, generator=g), torch.randn(2, 37, 53, 1, generator=g))
    colors = torch.rand(2, 300, 6, generator=g)
    cfg = RasterConfig(segment=7, chunk_elements=4096)

    def colour_grad(geometry_grad: bool) -> torch.Tensor:
        geo = [x.detach().requires_grad_(geometry_grad) for x in (p.means2d, p.conics, p.opacities)]
        c = colors.clone().requires_grad_()
        img, alpha = rasterize(*geo, c, p.radii, p.depths, 53, 37, cfg=cfg)
        ((img * weights[0]).sum() + (alpha * weights[1]).sum()).backward()
        assert c.grad is not None
        return c.grad

    full, frozen = colour_grad(True), colour_grad(False)
    assert paths == [False, True]  # the full pass, then the colours-only one
    assert full.abs().max() > 0
    assert_close(frozen, full, atol=1e-6, rtol=1e-5)


def test_chunking_does_not_change_results() -> None:
    scene = random_scene(400, seed=9)
    cams = random_cameras(1, seed=10, width=64, height=64)
    p = _project(scene, cams)
    cols = torch.rand(1, 400, 3)
    a = rasterize(p.means2d, p.conics, p.opacities, cols, p.radii, p.depths, 64, 64, cfg=RasterConfig())
    b = rasterize(
        p.means2d,
        p.conics,
        p.opacities,
        cols,
        p.radii,
        p.depths,
        64,
        64,
        cfg=RasterConfig(segment=2, chunk_elements=512),
    )
    assert_close(a[0], b[0], atol=1e-6, rtol=1e-5)
    assert_close(a[1], b[1], atol=1e-6, rtol=1e-5)
    assert math.isclose(float(a[1].max()), float(b[1].max()), abs_tol=1e-6)
