"""Thin adapter over ``gsplat.rasterization`` (CUDA only; gsplat is imported lazily here)."""

from __future__ import annotations

import torch
from torch import Tensor

from realm.errors import DeviceError
from realm.render._sh import sh_to_rgb
from realm.render._torch_backend import BackendArgs, camera_positions, make_meta
from realm.scene import GaussianScene


def gsplat_importable() -> bool:
    """True when the ``gsplat`` package can be imported (its CUDA extension is not touched)."""
    try:
        import gsplat  # noqa: F401
    except Exception:  # pragma: no cover - depends on the environment
        return False
    return True


def _rasterization(device: torch.device):
    """``gsplat.rasterization``, imported only for a CUDA device."""
    if device.type != "cuda":
        raise DeviceError(f"backend 'gsplat' needs the scene on CUDA, it is on {device}")
    try:
        from gsplat import rasterization
    except Exception as e:  # pragma: no cover - depends on the environment
        raise DeviceError(f"backend 'gsplat' requested but gsplat cannot be imported: {e}") from e
    return rasterization


def activated(scene: GaussianScene) -> tuple[Tensor, Tensor]:
    """(N, 3) scales and (N,) opacities of ``scene``; cached on the scene while its log-scales and
    opacity logits are unchanged (same tensors, same in-place version) and need no gradient, so that
    repeated renders of a frozen scene skip the two element-wise passes."""
    ls, ol = scene.log_scales, scene.opacity_logits
    if ls.requires_grad or ol.requires_grad:
        return scene.scales, scene.opacities
    key = (id(ls), ls._version, id(ol), ol._version)
    hit = scene.activated_cache
    if hit is not None and hit[0] == key:
        return hit[1], hit[2]
    scales, opac = scene.scales, scene.opacities
    scene.activated_cache = (key, scales, opac)
    return scales, opac


def render_gsplat(scene: GaussianScene, args: BackendArgs) -> tuple[Tensor, Tensor, dict]:
    """Render with gsplat's CUDA rasterizer; same contract (channel layout) as ``render_torch``."""
    rasterization = _rasterization(scene.device)

    viewmats, width, height = args.viewmats, args.width, args.height
    features, rgb, sh_degree, depth = args.features, args.rgb, args.sh_degree, args.depth
    c = viewmats.shape[0]
    n = scene.num_gaussians
    with_depth = depth != "none"
    bg = args.backgrounds
    if rgb and features is None:
        colors, sh_arg = scene.sh, sh_degree  # gsplat evaluates SH itself (fastest path)
        mode = "RGB"
    elif rgb:
        dirs = scene.means[None, :, :] - camera_positions(viewmats)[:, None, :]
        rgb_c = sh_to_rgb(sh_degree, dirs, scene.sh[None].expand(c, -1, -1, -1))  # (C, N, 3)
        colors = torch.cat([rgb_c, features[None].expand(c, -1, -1)], dim=-1)
        sh_arg, mode = None, "RGB"
        if bg is not None:
            bg = torch.cat([bg, bg.new_zeros(c, features.shape[1])], dim=-1)
    elif features is not None:
        colors, sh_arg, mode, bg = features, None, "RGB", None
    else:
        colors, sh_arg, mode, bg = scene.means.new_zeros(n, 1), None, "D", None
    if with_depth:
        acc = depth == "accumulated"
        mode = ("D" if acc else "ED") if mode == "D" else ("RGB+D" if acc else "RGB+ED")
    scales, opacities = activated(scene)
    img, alpha, gmeta = rasterization(
        scene.means,
        scene.quats,
        scales,
        opacities,
        colors,
        viewmats,
        args.Ks,
        width,
        height,
        near_plane=args.near,
        far_plane=args.far,
        eps2d=args.eps2d,
        sh_degree=sh_arg,
        packed=False,
        backgrounds=bg,
        render_mode=mode,
        rasterize_mode="antialiased" if args.antialiased else "classic",
    )
    radii = gmeta["radii"]
    if radii.ndim == 2:  # gsplat < 1.5: one isotropic radius per Gaussian
        radii = radii[..., None].expand(-1, -1, 2)
    meta = make_meta(
        "gsplat", radii, gmeta["means2d"], gmeta["depths"], gmeta["conics"], gmeta["opacities"], width, height
    )
    return img, alpha, meta
