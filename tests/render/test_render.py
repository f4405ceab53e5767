"""The public ``render`` API on the CPU (torch backend): options, shapes, gradients, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _render_ref import random_cameras, random_scene, reference_rasterize
from torch.testing import assert_close

from realm.errors import ConfigError, DeviceError
from realm.render import available_backends, project_gaussians, project_means, render, sh_to_rgb
from realm.render._torch_backend import camera_positions
from realm.scene import Cameras, GaussianScene


@pytest.fixture(scope="module")
def small() -> tuple[GaussianScene, Cameras]:
    return random_scene(250, seed=21), random_cameras(2, seed=22, width=48, height=40)


def test_outputs_match_reference_pipeline(small) -> None:
    """RGB from SH (gsplat's +0.5/clamp convention), features, expected depth and alpha in one call
    equal separate reference compositing of each map."""
    scene, cams = small
    feats = torch.randn(scene.num_gaussians, 6, generator=torch.Generator().manual_seed(0))
    bg = torch.tensor([[0.1, 0.2, 0.3], [1.0, 0.0, 0.5]])
    out = render(scene, cams, features=feats, backgrounds=bg, backend="torch")
    assert out.meta["backend"] == "torch"
    assert out.colors.shape == (2, 40, 48, 3) and out.features.shape == (2, 40, 48, 6)
    assert out.depth.shape == (2, 40, 48, 1) and out.alpha.shape == (2, 40, 48, 1)

    vm, K = cams.viewmats(), cams.Ks()
    p = project_gaussians(scene.means, scene.quats, scene.scales, scene.opacities, vm, K, 48, 40)
    dirs = scene.means[None] - camera_positions(vm)[:, None]
    rgb = sh_to_rgb(3, dirs, scene.sh[None].expand(2, -1, -1, -1))
    args = (p.means2d, p.conics, p.opacities)
    ref_rgb, ref_a = reference_rasterize(*args, rgb, p.radii, p.depths, 48, 40, backgrounds=bg)
    ref_f, _ = reference_rasterize(*args, feats[None].expand(2, -1, -1), p.radii, p.depths, 48, 40)
    ref_d, _ = reference_rasterize(*args, p.depths[..., None], p.radii, p.depths, 48, 40)
    assert_close(out.colors, ref_rgb, atol=1e-5, rtol=1e-5)
    assert_close(out.features, ref_f, atol=1e-5, rtol=1e-5)
    assert_close(out.alpha, ref_a, atol=1e-6, rtol=1e-6)
    assert_close(out.depth, ref_d / ref_a.clamp_min(1e-10), atol=1e-4, rtol=1e-4)
    # background shows where alpha is low
    empty = out.alpha[..., 0] < 1e-3
    assert empty.any()
    assert_close(out.colors[empty], bg[:, None, None].expand(-1, 40, 48, -1)[empty], atol=2e-3, rtol=0)


def test_depth_modes_rgb_flag_and_meta(small) -> None:
    scene, cams = small
    acc = render(scene, cams, depth="accumulated", rgb=False, backend="torch")
    exp = render(scene, cams, depth="expected", backend="torch")
    assert acc.colors is None and acc.features is None
    assert_close(acc.depth, exp.depth * exp.alpha, atol=1e-4, rtol=1e-4)
    none = render(scene, cams, depth="none", backend="torch")
    assert none.depth is None
    assert_close(none.colors, exp.colors)
    only_alpha = render(scene, cams, depth="none", rgb=False, backend="torch")
    assert only_alpha.colors is None and only_alpha.depth is None
    assert_close(only_alpha.alpha, exp.alpha)
    m = exp.meta
    n = scene.num_gaussians
    assert m["radii"].shape == (2, n) and m["radii"].dtype == torch.int32
    assert m["visible"].shape == (2, n) and m["visible"].dtype == torch.bool
    assert torch.equal(m["visible"], m["radii"] > 0)
    assert 0 < int(m["visible"].sum()) < 2 * n
    # depth of a visible pixel lies within the visible Gaussians' depth range
    d = exp.depth[exp.alpha > 0.5]
    zs = m["depths"][m["visible"]]
    assert (d > zs.min() - 1e-4).all() and (d < zs.max() + 1e-4).all()


def test_sh_degree_changes_colour_only(small) -> None:
    scene, cams = small
    full = render(scene, cams, backend="torch")
    dc = render(scene, cams, sh_degree=0, backend="torch")
    assert_close(full.alpha, dc.alpha)
    assert (full.colors - dc.colors).abs().max() > 1e-2
    # degree 0 is view independent: equals rendering clamp(0.5 + C0 * sh0) as plain features
    base = torch.clamp_min(scene.base_colors, 0.0)
    feat = render(scene, cams, features=base, rgb=False, depth="none", backend="torch")
    assert_close(dc.colors, feat.features, atol=1e-5, rtol=1e-5)


def test_gradients_reach_every_parameter(small) -> None:
    scene, cams = small
    leaves = {
        k: getattr(scene, k).clone().requires_grad_()
        for k in ("means", "quats", "log_scales", "opacity_logits", "sh")
    }
    s = scene.replace(**leaves)
    feats = torch.randn(scene.num_gaussians, 16, requires_grad=True)
    out = render(s, cams, features=feats, backend="torch")
    (out.colors.square().sum() + out.features.sum() + out.depth.sum() + out.alpha.sum()).backward()
    vis = out.meta["visible"].any(0)
    for name, x in [*leaves.items(), ("features", feats)]:
        assert x.grad is not None and torch.isfinite(x.grad).all(), name
        g = x.grad.reshape(x.shape[0], -1).abs().sum(1)
        assert (g[vis] > 0).float().mean() > 0.5, name
        assert (g[~vis] == 0).all(), name


def test_gradcheck_float64_tiny_scene() -> None:
    """Finite differences through the whole pipeline (projection, SH, tiled compositing)."""
    scene = random_scene(5, seed=3, sh_degree=1, dtype=torch.float64, spread=0.3)
    scene.log_scales += 0.8
    cams = random_cameras(1, seed=4, width=20, height=18, dist=2.5)
    feats = torch.randn(5, 2, dtype=torch.float64)
    names = ("means", "quats", "log_scales", "opacity_logits", "sh")

    def fn(means, quats, log_scales, opacity_logits, sh, feats):
        s = GaussianScene(
            means=means, quats=quats, log_scales=log_scales, opacity_logits=opacity_logits, sh=sh
        )
        o = render(s, cams, features=feats, backend="torch")
        return o.colors, o.features, o.depth, o.alpha

    inputs = tuple(getattr(scene, k).clone().requires_grad_() for k in names) + (feats.requires_grad_(),)
    assert render(scene, cams, backend="torch").meta["visible"].sum() == 5
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_project_means_matches_projection(small) -> None:
    scene, cams = small
    uv, z = project_means(scene, cams)
    out = render(scene, cams, backend="torch")
    assert_close(uv, out.meta["means2d"])
    assert_close(z, out.meta["depths"])
    # a point straight ahead of a camera lands on its principal point
    c2w = cams.cam_to_world[0]
    ahead = c2w[:3, 3] + 2.0 * c2w[:3, 2]
    one = GaussianScene(
        means=torch.tensor(ahead[None], dtype=torch.float32),
        quats=torch.tensor([[1.0, 0, 0, 0]]),
        log_scales=torch.zeros(1, 3),
        opacity_logits=torch.zeros(1),
        sh=torch.zeros(1, 1, 3),
    )
    uv1, z1 = project_means(one, cams[0])
    assert_close(uv1[0, 0], torch.tensor([cams.cx[0], cams.cy[0]], dtype=torch.float32), atol=1e-3, rtol=0)
    assert abs(float(z1) - 2.0) < 1e-5


def test_errors_and_backends(small) -> None:
    scene, cams = small
    mixed = Cameras.concat([cams[0], cams[1].resized_to(32, 32)])
    with pytest.raises(ConfigError, match="share one size"):
        render(scene, mixed)
    with pytest.raises(ConfigError, match="features"):
        render(scene, cams, features=torch.zeros(3, 2))
    with pytest.raises(ConfigError, match="sh_degree"):
        render(scene, cams, sh_degree=4)
    with pytest.raises(ConfigError, match="backgrounds"):
        render(scene, cams, backgrounds=torch.zeros(4))
    with pytest.raises(ConfigError, match="backend"):
        render(scene, cams, backend="vulkan")
    assert "torch" in available_backends()
    assert render(scene, cams[0]).meta["backend"] == "torch"  # auto on CPU
    if not torch.cuda.is_available():
        assert available_backends() == ["torch"]
        with pytest.raises(DeviceError):
            render(scene, cams, backend="gsplat")


def test_empty_and_offscreen_scenes(small) -> None:
    _, cams = small
    empty = GaussianScene.empty(sh_degree=3)
    out = render(empty, cams, backgrounds=torch.tensor([0.2, 0.4, 0.6]), backend="torch")
    assert (out.alpha == 0).all()
    assert_close(out.colors, torch.tensor([0.2, 0.4, 0.6]).expand(2, 40, 48, 3))
    behind = random_scene(50, seed=1)
    behind = behind.replace(means=behind.means * 0.01 + torch.tensor(cams.centers[0], dtype=torch.float32))
    out = render(behind, cams[0], near=0.5, backend="torch")
    assert not out.meta["visible"].any() and (out.alpha == 0).all()


def test_antialiased_lowers_opacity_of_small_gaussians(small) -> None:
    scene, cams = small
    classic = render(scene, cams, backend="torch")
    aa = render(scene, cams, antialiased=True, backend="torch")
    assert aa.alpha.sum() < classic.alpha.sum()
    assert_close(aa.meta["means2d"], classic.meta["means2d"])
    assert (aa.meta["opacities"] <= classic.meta["opacities"] + 1e-7).all()


def test_float64_matches_float32(small) -> None:
    scene, cams = small
    s64 = GaussianScene(
        **{k: getattr(scene, k).double() for k in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    )
    a, b = render(scene, cams, backend="torch"), render(s64, cams, backend="torch")
    assert b.colors.dtype == torch.float64
    assert_close(a.colors.double(), b.colors, atol=2e-4, rtol=1e-3)
    assert np.isfinite(b.depth.numpy()).all()


def test_cpu_thread_scope_restores_setting_and_keeps_results(small) -> None:
    from realm.render import RasterConfig

    scene, cams = small[0], small[1][0]
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        means = scene.means.clone().requires_grad_()
        out = render(scene.replace(means=means), cams, backend="torch", raster=RasterConfig(cpu_threads=1))
        assert torch.get_num_threads() == 2
        out.colors.sum().backward()
        assert torch.get_num_threads() == 2
        means2 = scene.means.clone().requires_grad_()
        ref = render(
            scene.replace(means=means2),
            cams,
            backend="torch",
            raster=RasterConfig(cpu_threads=None, segment=5),
        )
        ref.colors.sum().backward()
        assert_close(out.colors, ref.colors, atol=1e-6, rtol=1e-5)
        assert_close(means.grad, means2.grad, atol=1e-4, rtol=1e-4)
    finally:
        torch.set_num_threads(old)
