"""GPU parity: the pure-PyTorch backend on CUDA vs gsplat's CUDA rasterizer (images and gradients).

Run on a CUDA machine with gsplat installed: ``python -m pytest -m gpu tests/render -q -s``
(``-s`` shows the printed max abs differences).
"""

from __future__ import annotations

import pytest
import torch
from _render_ref import random_cameras, random_scene

from realm.render import available_backends, render

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "sh")


def _gsplat_or_skip() -> None:
    if "gsplat" not in available_backends():
        pytest.skip("gsplat is not importable")


def _gsplat_version() -> tuple[int, ...]:
    from importlib.metadata import version

    return tuple(int(x) for x in version("gsplat").split("+")[0].split(".")[:2] if x.isdigit())


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def _render_both(scene, cams, feats, **kw):
    outs = {}
    for backend in ("torch", "gsplat"):
        leaves = {k: getattr(scene, k).detach().clone().requires_grad_() for k in PARAMS}
        f = feats.detach().clone().requires_grad_()
        out = render(scene.replace(**leaves), cams, features=f, backend=backend, **kw)
        outs[backend] = (out, leaves, f)
    return outs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_torch_backend_matches_gsplat_on_cuda(seed: int) -> None:
    _gsplat_or_skip()
    dev = torch.device("cuda")
    scene = random_scene(4000, seed=seed, spread=1.2).to(dev)
    scene.opacity_logits += 1.0  # denser: exercises early termination
    cams = random_cameras(2, seed=100 + seed, width=160, height=120, dist=3.0)
    g = torch.Generator(device="cpu").manual_seed(seed)
    feats = torch.randn(scene.num_gaussians, 16, generator=g).to(dev)
    bg = torch.rand(2, 3, generator=g).to(dev)
    outs = _render_both(scene, cams, feats, backgrounds=bg)
    (ot, lt, ft), (og, lg, fg) = outs["torch"], outs["gsplat"]
    assert ot.meta["backend"] == "torch" and og.meta["backend"] == "gsplat"
    assert render(scene, cams[0]).meta["backend"] == "gsplat"  # auto on CUDA

    vis_t, vis_g = ot.meta["visible"], og.meta["visible"]
    print(f"\nseed {seed}: visible torch {int(vis_t.sum())} gsplat {int(vis_g.sum())}")
    assert (vis_t != vis_g).float().mean() < 1e-3
    if _gsplat_version() >= (1, 5):  # older gsplat uses one isotropic 3-sigma radius
        assert (ot.meta["radii_xy"] - og.meta["radii_xy"]).abs().max() <= 1

    mask = (ot.alpha > 0.5).float().detach()
    maps = {
        "colors": (ot.colors, og.colors),
        "features": (ot.features, og.features),
        "depth": (ot.depth * mask, og.depth * mask),
        "alpha": (ot.alpha, og.alpha),
    }
    for name, (a, b) in maps.items():
        d = (a - b).abs()
        print(
            f"  {name:<9} max abs diff {float(d.max()):.3e}  mean {float(d.mean()):.3e}  rel {_rel(a, b):.2e}"
        )
        assert float(d.mean()) < 1e-4 * max(1.0, float(b.abs().mean())), name
        assert _rel(a, b) < 1e-3, name

    gen = torch.Generator(device="cpu").manual_seed(1000 + seed)
    w = {k: torch.randn(v[0].shape, generator=gen).to(dev) for k, v in maps.items()}
    for out, _, _ in (outs["torch"], outs["gsplat"]):
        loss = (
            (out.colors * w["colors"]).sum()
            + (out.features * w["features"]).sum()
            + (out.depth * mask * w["depth"]).sum()
            + (out.alpha * w["alpha"]).sum()
        )
        loss.backward()
    for k in PARAMS:
        a, b = lt[k].grad, lg[k].grad
        print(f"  d/d{k:<15} max abs diff {float((a - b).abs().max()):.3e}  rel {_rel(a, b):.2e}")
        assert _rel(a, b) < 2e-2, k
    print(
        f"  d/dfeatures        max abs diff {float((ft.grad - fg.grad).abs().max()):.3e}  rel {_rel(ft.grad, fg.grad):.2e}"
    )
    assert _rel(ft.grad, fg.grad) < 1e-2


def test_rgb_only_and_feature_only_paths_match_on_cuda() -> None:
    """The gsplat adapter's other channel layouts: SH-only (gsplat evaluates SH), features only,
    accumulated depth only."""
    _gsplat_or_skip()
    dev = torch.device("cuda")
    scene = random_scene(3000, seed=7).to(dev)
    cams = random_cameras(3, seed=8, width=96, height=80)
    feats = torch.rand(scene.num_gaussians, 5, device=dev)
    for kw in (
        dict(depth="none"),
        dict(rgb=False, features=feats, depth="none"),
        dict(rgb=False, depth="accumulated"),
        dict(sh_degree=1, depth="expected"),
    ):
        a = render(scene, cams, backend="torch", **kw)
        b = render(scene, cams, backend="gsplat", **kw)
        for name in ("colors", "features", "depth", "alpha"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), (kw, name)
            if x is not None:
                if name == "depth" and kw.get("depth") == "expected":
                    m = (a.alpha > 0.5).float()
                    x, y = x * m, y * m
                print(f"  {sorted(kw)} {name}: max abs diff {float((x - y).abs().max()):.3e}")
                assert _rel(x, y) < 1e-3, (kw, name)
