"""Colour maths: sRGB <-> CIELAB (D65) and statistics transfer, in torch (any device, any float dtype).

sRGB values are display-referred in [0, 1] (3DGS colours are treated as sRGB). Lab has L in [0, 100].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from realm.scene import SH_C0

# sRGB (linear) -> XYZ, D65 white (IEC 61966-2-1)
_RGB_TO_XYZ = (
    (0.4124564, 0.3575761, 0.1804375),
    (0.2126729, 0.7151522, 0.0721750),
    (0.0193339, 0.1191920, 0.9503041),
)
_WHITE_D65 = (0.95047, 1.0, 1.08883)
_EPS = 216.0 / 24389.0  # CIE epsilon (6/29)^3
_KAPPA = 24389.0 / 27.0  # CIE kappa


def srgb_to_linear(c: Tensor) -> Tensor:
    return torch.where(c <= 0.04045, c / 12.92, ((c.clamp_min(0) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: Tensor) -> Tensor:
    return torch.where(c <= 0.0031308, 12.92 * c, 1.055 * c.clamp_min(0) ** (1 / 2.4) - 0.055)


def srgb_to_lab(rgb: Tensor) -> Tensor:
    """(..., 3) sRGB in [0, 1] -> (..., 3) CIELAB (L*, a*, b*), D65."""
    assert rgb.shape[-1] == 3, rgb.shape
    m = torch.tensor(_RGB_TO_XYZ, dtype=rgb.dtype, device=rgb.device)
    white = torch.tensor(_WHITE_D65, dtype=rgb.dtype, device=rgb.device)
    xyz = (srgb_to_linear(rgb) @ m.T) / white
    f = torch.where(xyz > _EPS, xyz.clamp_min(_EPS) ** (1 / 3), (_KAPPA * xyz + 16) / 116)
    fx, fy, fz = f.unbind(-1)
    return torch.stack([116 * fy - 16, 500 * (fx - fy), 200 * (fy - fz)], -1)


def lab_to_srgb(lab: Tensor) -> Tensor:
    """(..., 3) CIELAB (D65) -> (..., 3) sRGB (not clipped: out-of-gamut colours leave [0, 1])."""
    assert lab.shape[-1] == 3, lab.shape
    m = torch.tensor(_RGB_TO_XYZ, dtype=lab.dtype, device=lab.device)
    white = torch.tensor(_WHITE_D65, dtype=lab.dtype, device=lab.device)
    L, a, b = lab.unbind(-1)
    fy = (L + 16) / 116
    fx = fy + a / 500
    fz = fy - b / 200
    f = torch.stack([fx, fy, fz], -1)
    xyz = torch.where(f**3 > _EPS, f**3, (116 * f - 16) / _KAPPA)
    # L itself decides y (CIE inverse)
    y = torch.where(L > _KAPPA * _EPS, fy**3, L / _KAPPA)
    xyz = torch.stack([xyz[..., 0], y, xyz[..., 2]], -1) * white
    return linear_to_srgb(xyz @ torch.linalg.inv(m).T)


def dc_to_rgb(dc: Tensor) -> Tensor:
    """SH DC coefficients (..., 3) -> view-independent colour (0.5 + C0 * dc), not clamped."""
    return 0.5 + SH_C0 * dc


def rgb_to_dc(rgb: Tensor) -> Tensor:
    """Colour (..., 3) -> SH DC coefficients (inverse of :func:`dc_to_rgb`)."""
    return (rgb - 0.5) / SH_C0


@dataclass(frozen=True)
class ColorStats:
    """Per-channel mean and standard deviation of colours in CIELAB."""

    mean: Tensor
    """(3,) mean (L*, a*, b*)."""
    std: Tensor
    """(3,) standard deviation (L*, a*, b*)."""


def lab_stats(lab: Tensor, weights: Tensor | None = None) -> ColorStats:
    """(Weighted) per-channel mean/std of Lab colours (M, 3); weights (M,) >= 0."""
    assert lab.ndim == 2 and lab.shape[1] == 3, lab.shape
    if lab.shape[0] == 0:
        raise ValueError("colour statistics of an empty set")
    w = torch.ones(lab.shape[0], dtype=lab.dtype, device=lab.device) if weights is None else weights.to(lab)
    w = w.clamp_min(0)
    w = w / w.sum().clamp_min(1e-12)
    mean = (w[:, None] * lab).sum(0)
    std = ((w[:, None] * (lab - mean) ** 2).sum(0)).sqrt()
    return ColorStats(mean=mean, std=std)


def transfer_lab_stats(lab: Tensor, source: ColorStats, target: ColorStats, *, min_std: float) -> Tensor:
    """Reinhard-style transfer: ``(lab - mu_s) * sigma_t / sigma_s + mu_t`` per channel.

    ``min_std`` floors the source std (Lab units) so a flat source is not blown up.
    """
    gain = target.std.to(lab) / source.std.to(lab).clamp_min(min_std)
    return (lab - source.mean.to(lab)) * gain + target.mean.to(lab)
