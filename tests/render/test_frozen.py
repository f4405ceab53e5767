"""FrozenRaster: set up once, then render features; must equal render(features=...) and its gradients."""

from __future__ import annotations

import pytest
import torch
from _render_ref import random_cameras, random_scene

from realm.errors import ConfigError
from realm.render import available_backends, render
from realm.render._frozen import FrozenRaster


def _check(scene, cams, backend: str, atol: float, mode: str = "raster") -> None:
    g = torch.Generator().manual_seed(3)
    feats = torch.rand(scene.num_gaussians, 3, generator=g).to(scene.device)
    fr = FrozenRaster.build(scene, cams, backend=backend, min_weight=0.0, mode=mode)
    a_in = feats.clone().requires_grad_()
    b_in = feats.clone().requires_grad_()
    a = fr.render(a_in)
    b = render(scene, cams, features=b_in, rgb=False, depth="none", backend=backend).features
    assert a.shape == b.shape == (len(cams), int(cams.height[0]), int(cams.width[0]), 3)
    torch.testing.assert_close(a, b, atol=atol, rtol=1e-4)
    w = torch.rand(a.shape, generator=g).to(scene.device)
    (a * w).sum().backward()
    (b * w).sum().backward()
    torch.testing.assert_close(a_in.grad, b_in.grad, atol=atol * 10, rtol=1e-3)
    # weight mass = gradient of the summed map w.r.t. a constant feature
    ones = torch.ones(scene.num_gaussians, 1, device=scene.device, requires_grad=True)
    render(scene, cams, features=ones, rgb=False, depth="none", backend=backend).features.sum().backward()
    torch.testing.assert_close(fr.weight_mass(), ones.grad[:, 0], atol=atol * 10, rtol=1e-3)
    assert float(fr.weight_mass().sum()) > 10.0  # the views do see the scene


def test_frozen_raster_matches_render_on_cpu() -> None:
    scene = random_scene(1500, seed=0, spread=1.0)
    cams = random_cameras(2, seed=7, width=64, height=48, dist=3.0)
    _check(scene, cams, "torch", atol=2e-4)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("mode", ["raster", "weights"])
def test_frozen_raster_matches_render_with_gsplat(mode: str) -> None:
    if "gsplat" not in available_backends():
        pytest.skip("gsplat is not importable")
    scene = random_scene(20_000, seed=1, spread=1.2).to(torch.device("cuda"))
    cams = random_cameras(3, seed=8, width=160, height=120, dist=3.0)
    _check(scene, cams, "gsplat", atol=1e-5, mode=mode)


def test_frozen_raster_rejects_unknown_mode() -> None:
    scene = random_scene(50, seed=0)
    cams = random_cameras(1, seed=1, width=16, height=12)
    with pytest.raises(ConfigError, match="mode 'fast'"):
        FrozenRaster.build(scene, cams, backend="torch", mode="fast")


def test_columns_render_the_kept_gaussians_alone():
    """``FrozenRaster.columns(keep)`` renders features of the kept Gaussians as the full raster renders
    them with zeros on every other Gaussian."""
    scene = random_scene(1500, seed=0, spread=1.0)
    cams = random_cameras(2, seed=7, width=64, height=48, dist=3.0)
    fr = FrozenRaster.build(scene, cams, backend="torch")
    g = torch.Generator().manual_seed(3)
    keep = torch.nonzero(torch.rand(scene.num_gaussians, generator=g) < 0.4).squeeze(1)
    feats = torch.rand(len(keep), 2, generator=g)
    full = torch.zeros(scene.num_gaussians, 2)
    full[keep] = feats
    sub = fr.columns(keep)
    assert sub is not None and sub.num_gaussians == len(keep)
    torch.testing.assert_close(sub.render(feats), fr.render(full), rtol=1e-5, atol=1e-6)
    assert fr.render(full).abs().sum() > 0
