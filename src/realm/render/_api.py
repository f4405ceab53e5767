"""The render entry point (contract shared by every backend).

The backends live in ``_torch_backend.py`` (pure PyTorch, any device) and ``_gsplat_backend.py``
(gsplat's CUDA rasterizer). Both follow gsplat's conventions exactly: EWA projection with a 0.3 px^2
low-pass, SH colours ``clamp_min(sh + 0.5, 0)``, alpha ``min(0.999, o exp(-sigma))``, contributions
below 1/255 skipped, compositing stopped before transmittance reaches 1e-4.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from realm.errors import ConfigError, DeviceError
from realm.render._projection import project_points
from realm.render._rasterize import RasterConfig
from realm.render._torch_backend import BackendArgs, render_torch
from realm.scene import Cameras, GaussianScene

DepthMode = Literal["expected", "accumulated", "none"]
BACKENDS = ("auto", "torch", "gsplat")


@dataclass(frozen=True)
class RenderOutput:
    """Rendered maps for C cameras of one common size H x W.

    colors:   (C, H, W, 3) RGB (background composited) or None when ``rgb=False``.
    features: (C, H, W, D) alpha-blended per-Gaussian features (no background) or None.
    depth:    (C, H, W, 1) depth along the camera z axis ("expected": normalised by alpha;
              "accumulated": sum of weights * z) or None.
    alpha:    (C, H, W, 1) accumulated opacity.
    meta:     ``backend`` (name actually used), ``radii`` (C, N) int32 (max of the x/y bounding-box
              half sizes in pixels, 0 = culled), ``radii_xy`` (C, N, 2), ``visible`` (C, N) bool
              (passed near/far, opacity and off-screen culling), ``means2d`` (C, N, 2) pixels,
              ``depths`` (C, N) camera z, ``conics`` (C, N, 3), ``opacities`` (C, N), ``width``,
              ``height``, ``n_gaussians``.
    """

    colors: Tensor | None
    features: Tensor | None
    depth: Tensor | None
    alpha: Tensor
    meta: dict


def available_backends() -> list[str]:
    """Backends usable on this machine: always ``"torch"``; ``"gsplat"`` when CUDA is available and
    gsplat imports (its CUDA extension is not built or loaded here)."""
    from realm.render._gsplat_backend import gsplat_importable

    out = ["torch"]
    if torch.cuda.is_available() and gsplat_importable():
        out.append("gsplat")
    return out


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"auto"`` -> ``"gsplat"`` when ``device`` is CUDA and gsplat imports, else ``"torch"``."""
    if backend not in BACKENDS:
        raise ConfigError(f"render backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == "auto":
        from realm.render._gsplat_backend import gsplat_importable

        return "gsplat" if device.type == "cuda" and gsplat_importable() else "torch"
    if backend == "gsplat" and device.type != "cuda":
        raise DeviceError(f"render backend 'gsplat' needs a CUDA scene, the scene is on {device}")
    return backend


def common_size(cameras: Cameras) -> tuple[int, int]:
    """The (width, height) shared by every camera; ConfigError if they differ or there are none."""
    if len(cameras) == 0:
        raise ConfigError("render needs at least one camera, got 0")
    w, h = cameras.width, cameras.height
    w0, h0 = int(w[0]), int(h[0])
    if len(w) > 1 and ((w != w0).any() or (h != h0).any()):
        sizes = sorted({(int(a), int(b)) for a, b in zip(w, h, strict=True)})
        raise ConfigError(f"cameras of one render call must share one size, got {sizes}")
    return w0, h0


def project_means(scene: GaussianScene, cameras: Cameras) -> tuple[Tensor, Tensor]:
    """Pinhole projection of the Gaussian centres (no culling, differentiable).

    Returns:
        uv (C, N, 2) pixel coordinates (pixel centres at +0.5, x right, y down) and camera-z depth (C, N).
    """
    dev = scene.device
    return project_points(
        scene.means, cameras.viewmats(dev).to(scene.means.dtype), cameras.Ks(dev).to(scene.means.dtype)
    )


_CAMERA_CACHE: dict[tuple, tuple[Tensor, Tensor]] = {}
_CAMERA_CACHE_SIZE = 256


def _camera_tensors(cameras: Cameras, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(C, 4, 4) world-to-camera and (C, 3, 3) intrinsics on ``device``.

    Cached by value (the cameras' bytes), so re-rendering the same views costs no host-to-device copy;
    a miss is one pinned, asynchronous copy on CUDA (no host/device synchronisation). The key is built
    from the raw arrays (no intermediate copies): this runs before every render's first kernel launch."""
    key = (
        cameras.world_to_cam.tobytes(),
        cameras.fx.tobytes(),
        cameras.fy.tobytes(),
        cameras.cx.tobytes(),
        cameras.cy.tobytes(),
        device,
        dtype,
    )
    hit = _CAMERA_CACHE.get(key)
    if hit is not None:
        return hit
    c = len(cameras)
    host = np.concatenate([cameras.world_to_cam.reshape(c, 16), cameras.K().reshape(c, 9)], axis=1)
    host = host.astype(np.float32 if dtype == torch.float32 else np.float64)
    both = torch.from_numpy(host)
    if device.type == "cuda":
        both = both.pin_memory().to(device, non_blocking=True)
    else:
        both = both.to(device)
    out = both[:, :16].reshape(c, 4, 4).contiguous(), both[:, 16:].reshape(c, 3, 3).contiguous()
    if len(_CAMERA_CACHE) >= _CAMERA_CACHE_SIZE:
        _CAMERA_CACHE.pop(next(iter(_CAMERA_CACHE)))
    _CAMERA_CACHE[key] = out
    return out


def _check_backgrounds(backgrounds: Tensor | None, c: int, like: Tensor) -> Tensor | None:
    if backgrounds is None:
        return None
    bg = torch.as_tensor(backgrounds, dtype=like.dtype, device=like.device)
    if bg.shape == (3,):
        bg = bg[None].expand(c, 3)
    if bg.shape != (c, 3):
        raise ConfigError(f"backgrounds must have shape (3,) or ({c}, 3), got {tuple(bg.shape)}")
    return bg


def render(
    scene: GaussianScene,
    cameras: Cameras,
    *,
    features: Tensor | None = None,
    rgb: bool = True,
    sh_degree: int | None = None,
    backgrounds: Tensor | None = None,
    depth: DepthMode = "expected",
    near: float = 0.01,
    far: float = 1e10,
    backend: str = "auto",
    eps2d: float = 0.3,
    antialiased: bool = False,
    raster: RasterConfig | None = None,
) -> RenderOutput:
    """Render ``scene`` from ``cameras`` (all of one size), differentiably w.r.t. every Gaussian
    parameter and ``features`` (N, D).

    All requested maps (RGB, features, depth) are composited in one rasterisation pass.

    Args:
        scene: the Gaussians (any device; the cameras are moved to it).
        cameras: C cameras of one common width x height.
        features: optional (N, D) per-Gaussian features, any D >= 1, blended without background.
        rgb: render view-dependent colour from the SH coefficients.
        sh_degree: SH degree to use (default: the scene's), at most the scene's.
        backgrounds: optional (3,) or (C, 3) RGB background composited behind the colours.
        depth: "expected" (accumulated z / alpha), "accumulated" (sum of weights * z) or "none".
        near, far: camera-z culling planes (scene units).
        backend: "auto", "torch" or "gsplat" (see :func:`available_backends`).
        eps2d: low-pass variance in pixels^2 added to every 2D covariance (gsplat's 0.3).
        antialiased: gsplat's ``rasterize_mode="antialiased"`` opacity compensation.
        raster: speed/memory knobs of the torch backend (tile size, segment, CPU threads); results
            do not depend on them. Ignored by gsplat.
    """
    width, height = common_size(cameras)
    device = scene.device
    name = resolve_backend(backend, device)
    c = len(cameras)
    dtype = scene.means.dtype
    if sh_degree is None:
        sh_degree = scene.sh_degree
    if not 0 <= sh_degree <= scene.sh_degree:
        raise ConfigError(f"sh_degree={sh_degree} is not in 0..{scene.sh_degree} (the scene's SH degree)")
    if depth not in ("expected", "accumulated", "none"):
        raise ConfigError(f"depth={depth!r} is not one of 'expected', 'accumulated', 'none'")
    if not 0 <= near < far:
        raise ConfigError(f"need 0 <= near < far, got near={near}, far={far}")
    if features is not None:
        if features.ndim != 2 or features.shape[0] != scene.num_gaussians or features.shape[1] < 1:
            raise ConfigError(
                f"features must have shape (N={scene.num_gaussians}, D>=1), got {tuple(features.shape)}"
            )
        features = features.to(device=device, dtype=dtype)
    bg = _check_backgrounds(backgrounds, c, scene.means) if rgb else None
    viewmats, Ks = _camera_tensors(cameras, device, dtype)
    args = BackendArgs(
        viewmats, Ks, width, height, features, rgb, sh_degree, bg, depth, near, far, eps2d, antialiased
    )
    if name == "gsplat":
        from realm.render._gsplat_backend import render_gsplat

        maps, alpha, meta = render_gsplat(scene, args)
    else:
        maps, alpha, meta = render_torch(scene, args, raster=raster)
    # channel layout shared by the backends: [RGB (3)] [features (D)] [depth (1)]
    i = 0
    colors = feats = dep = None
    if rgb:
        colors, i = maps[..., :3], 3
    if features is not None:
        feats, i = maps[..., i : i + features.shape[1]], i + features.shape[1]
    if depth != "none":
        dep = maps[..., -1:]
    return RenderOutput(colors=colors, features=feats, depth=dep, alpha=alpha, meta=meta)
