"""The render entry point (contract shared by every backend).

NOTE: placeholder contract written first so that other modules can code against it; the backends
live in ``_torch_backend.py`` and ``_gsplat_backend.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import Tensor

from realm.scene import Cameras, GaussianScene

DepthMode = Literal["expected", "accumulated", "none"]


@dataclass(frozen=True)
class RenderOutput:
    """Rendered maps for C cameras of one common size H x W.

    colors:   (C, H, W, 3) RGB (background composited) or None when ``rgb=False``.
    features: (C, H, W, D) alpha-blended per-Gaussian features (no background) or None.
    depth:    (C, H, W, 1) depth along the camera z axis ("expected": normalised by alpha;
              "accumulated": sum of weights * z) or None.
    alpha:    (C, H, W, 1) accumulated opacity.
    meta:     backend name and diagnostics (e.g. ``radii`` (C, N), ``visible`` (C, N) bool).
    """

    colors: Tensor | None
    features: Tensor | None
    depth: Tensor | None
    alpha: Tensor
    meta: dict


def available_backends() -> list[str]:
    raise NotImplementedError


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
) -> RenderOutput:
    """Render ``scene`` from ``cameras`` (all of one size), differentiably w.r.t. every Gaussian
    parameter and ``features`` (N, D)."""
    raise NotImplementedError
