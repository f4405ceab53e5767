"""The gsplat adapter's option mapping, checked on the CPU against a stand-in for
``gsplat.rasterization`` that follows its documented semantics (render modes, SH when ``sh_degree``
is set, backgrounds padded for the depth channel, expected depth normalised by alpha)."""

from __future__ import annotations

import pytest
import torch
from _render_ref import random_cameras, random_scene
from torch.testing import assert_close

import realm.render._api as api
import realm.render._gsplat_backend as gb
from realm.render import project_gaussians, render, sh_to_rgb
from realm.render._rasterize import rasterize

CALLS: list[dict] = []


def fake_rasterization(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmats,
    Ks,
    width,
    height,
    *,
    near_plane,
    far_plane,
    eps2d,
    sh_degree,
    packed,
    backgrounds,
    render_mode,
    rasterize_mode,
):
    """gsplat.rendering.rasterization (packed=False) re-expressed with realm's reference pieces."""
    assert packed is False and render_mode in ("RGB", "D", "ED", "RGB+D", "RGB+ED")
    CALLS.append(
        dict(render_mode=render_mode, sh_degree=sh_degree, channels=colors.shape[-1], bg=backgrounds)
    )
    c, n = viewmats.shape[0], means.shape[0]
    p = project_gaussians(
        means, quats, scales, opacities, viewmats, Ks, width, height, eps2d=eps2d, near=near_plane,
        far=far_plane, antialiased=rasterize_mode == "antialiased",
    )  # fmt: skip
    if sh_degree is None:
        cols = colors if colors.dim() == 3 else colors[None].expand(c, n, -1)
    else:
        campos = torch.inverse(viewmats)[:, :3, 3]
        cols = sh_to_rgb(sh_degree, means[None] - campos[:, None], colors[None].expand(c, -1, -1, -1))
    if render_mode in ("RGB+D", "RGB+ED"):
        cols = torch.cat([cols, p.depths[..., None]], -1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, torch.zeros(c, 1)], -1)
    elif render_mode in ("D", "ED"):
        cols = p.depths[..., None]
        backgrounds = None if backgrounds is None else torch.zeros(c, 1)
    img, alpha = rasterize(
        p.means2d, p.conics, p.opacities, cols, p.radii, p.depths, width, height, backgrounds=backgrounds
    )
    if render_mode in ("ED", "RGB+ED"):
        img = torch.cat([img[..., :-1], img[..., -1:] / alpha.clamp(min=1e-10)], -1)
    meta = dict(radii=p.radii, means2d=p.means2d, depths=p.depths, conics=p.conics, opacities=p.opacities)
    return img, alpha, meta


@pytest.fixture
def fake_gsplat(monkeypatch):
    monkeypatch.setattr(gb, "_rasterization", lambda device: fake_rasterization)
    real = api.resolve_backend
    monkeypatch.setattr(api, "resolve_backend", lambda b, d: "gsplat" if b == "gsplat" else real(b, d))
    CALLS.clear()
    return CALLS


@pytest.mark.parametrize(
    ("kw", "mode", "sh"),
    [
        (dict(depth="none"), "RGB", 3),
        (dict(depth="expected"), "RGB+ED", 3),
        (dict(depth="accumulated", sh_degree=1), "RGB+D", 1),
        (dict(depth="expected", features=True), "RGB+ED", None),
        (dict(rgb=False, features=True, depth="none"), "RGB", None),
        (dict(rgb=False, depth="accumulated"), "D", None),
        (dict(rgb=False, depth="none"), "D", None),
        (dict(depth="expected", antialiased=True), "RGB+ED", 3),
    ],
)
def test_gsplat_adapter_maps_options(fake_gsplat, kw: dict, mode: str, sh: int | None) -> None:
    scene = random_scene(200, seed=4)
    cams = random_cameras(2, seed=5, width=40, height=32)
    kw = dict(kw)
    if kw.get("features") is True:
        kw["features"] = torch.randn(200, 7, generator=torch.Generator().manual_seed(1))
    bg = torch.tensor([[0.3, 0.1, 0.9], [0.0, 1.0, 0.2]])
    a = render(scene, cams, backend="gsplat", backgrounds=bg, **kw)
    b = render(scene, cams, backend="torch", backgrounds=bg, **kw)
    (call,) = fake_gsplat
    assert call["render_mode"] == mode and call["sh_degree"] == sh
    assert a.meta["backend"] == "gsplat"
    for name in ("colors", "features", "depth", "alpha"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.shape == y.shape, name
            assert_close(x, y, atol=2e-5, rtol=1e-4, msg=name)
    assert torch.equal(a.meta["visible"], b.meta["visible"])
    assert torch.equal(a.meta["radii"], b.meta["radii"])
