"""The pure-PyTorch backend: gsplat's math (EWA projection, SH colours, tiled compositing) on any device."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from realm.render._projection import project_gaussians
from realm.render._rasterize import RasterConfig, rasterize, thread_scoped
from realm.render._sh import sh_to_rgb
from realm.scene import GaussianScene

EXPECTED_DEPTH_MIN_ALPHA = 1e-10
"""Expected depth = accumulated depth / max(alpha, this) (gsplat's clamp)."""


def camera_positions(viewmats: Tensor) -> Tensor:
    """(C, 4, 4) world-to-camera -> (C, 3) camera centres in world coordinates."""
    rot, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -torch.einsum("cji,cj->ci", rot, t)


class RenderMeta(dict):
    """``RenderOutput.meta``: a dict whose ``radii`` and ``visible`` entries are derived from
    ``radii_xy`` on first access (two fewer kernels per render when nobody reads them)."""

    _DERIVED = ("radii", "visible")

    def __missing__(self, key: str):
        if key == "radii":
            value = self["radii_xy"].amax(dim=-1)
        elif key == "visible":
            value = (self["radii_xy"] > 0).all(dim=-1)
        else:
            raise KeyError(key)
        self[key] = value
        return value

    def get(self, key, default=None):
        return self[key] if key in self else default

    def __contains__(self, key) -> bool:
        return dict.__contains__(self, key) or key in self._DERIVED


def make_meta(
    backend: str,
    radii: Tensor,
    means2d: Tensor,
    depths: Tensor,
    conics: Tensor,
    opacities: Tensor,
    width: int,
    height: int,
) -> dict:
    """The ``RenderOutput.meta`` dict every backend returns (radii (C, N, 2) int)."""
    return RenderMeta(
        backend=backend,
        radii_xy=radii,
        means2d=means2d,
        depths=depths,
        conics=conics,
        opacities=opacities,
        width=width,
        height=height,
        n_gaussians=int(radii.shape[1]),
    )


@dataclass(frozen=True)
class BackendArgs:
    """Everything :func:`realm.render.render` hands a backend besides the Gaussians, checked and on the
    scene's device (see its arguments)."""

    viewmats: Tensor
    """(C, 4, 4) world-to-camera matrices."""
    Ks: Tensor
    """(C, 3, 3) intrinsics."""
    width: int
    height: int
    features: Tensor | None
    rgb: bool
    sh_degree: int
    backgrounds: Tensor | None
    """(C, 3) or None."""
    depth: str
    near: float
    far: float
    eps2d: float
    antialiased: bool


def render_torch(
    scene: GaussianScene, args: BackendArgs, *, raster: RasterConfig | None = None
) -> tuple[Tensor, Tensor, dict]:
    """Render with the reference backend; see :func:`realm.render.render` for the arguments.

    Returns ``(maps, alpha, meta)``: maps (C, H, W, X) hold, in order, RGB (3, if ``rgb``), the
    features (D, if given) and depth (1, if ``depth != "none"``; also when nothing else is asked);
    alpha is (C, H, W, 1).
    """
    cfg = raster or RasterConfig()
    names = ("means", "quats", "log_scales", "opacity_logits", "sh")

    def run(means, quats, log_scales, opacity_logits, sh, feats, bg):
        s = scene.replace(
            means=means, quats=quats, log_scales=log_scales, opacity_logits=opacity_logits, sh=sh
        )
        return _render(s, replace(args, features=feats, backgrounds=bg), cfg)

    inputs = [getattr(scene, k) for k in names] + [args.features, args.backgrounds]
    img, alpha, meta = thread_scoped(cfg, scene.device, inputs, run)
    return img, alpha, meta


def _render(scene: GaussianScene, args: BackendArgs, cfg: RasterConfig) -> tuple[Tensor, Tensor, dict]:
    viewmats, width, height = args.viewmats, args.width, args.height
    features, backgrounds, depth = args.features, args.backgrounds, args.depth
    c = viewmats.shape[0]
    proj = project_gaussians(
        scene.means,
        scene.quats,
        scene.scales,
        scene.opacities,
        viewmats,
        args.Ks,
        width,
        height,
        eps2d=args.eps2d,
        near=args.near,
        far=args.far,
        antialiased=args.antialiased,
    )
    parts: list[Tensor] = []
    bg_parts: list[Tensor] = []
    dtype = scene.means.dtype
    if args.rgb:
        dirs = scene.means[None, :, :] - camera_positions(viewmats)[:, None, :]  # (C, N, 3)
        colors = sh_to_rgb(args.sh_degree, dirs, scene.sh[None].expand(c, -1, -1, -1))  # (C, N, 3)
        parts.append(colors)
        bg_parts.append(
            backgrounds if backgrounds is not None else torch.zeros(c, 3, dtype=dtype, device=viewmats.device)
        )
    if features is not None:
        parts.append(features[None].expand(c, -1, -1))
        bg_parts.append(torch.zeros(c, features.shape[1], dtype=dtype, device=viewmats.device))
    if depth != "none" or not parts:
        parts.append(proj.depths[..., None])
        bg_parts.append(torch.zeros(c, 1, dtype=dtype, device=viewmats.device))
    channels = torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
    bg = torch.cat(bg_parts, dim=-1) if (args.rgb and backgrounds is not None) else None

    img, alpha = rasterize(
        proj.means2d,
        proj.conics,
        proj.opacities,
        channels,
        proj.radii,
        proj.depths,
        width,
        height,
        backgrounds=bg,
        cfg=cfg,
    )
    if depth == "expected":
        img = torch.cat([img[..., :-1], img[..., -1:] / alpha.clamp(min=EXPECTED_DEPTH_MIN_ALPHA)], dim=-1)
    meta = make_meta(
        "torch", proj.radii, proj.means2d, proj.depths, proj.conics, proj.opacities, width, height
    )
    return img, alpha, meta
