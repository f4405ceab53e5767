"""Image metrics of training and evaluation: PSNR and SSIM (Gaussian window, as gsplat's trainer uses)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

SSIM_WINDOW = 11
"""SSIM window side in pixels."""
SSIM_SIGMA = 1.5
"""SSIM Gaussian window standard deviation in pixels."""
SSIM_C1 = 0.01**2
"""SSIM stabiliser of the means (images in [0, 1])."""
SSIM_C2 = 0.03**2
"""SSIM stabiliser of the variances."""
_MSE_FLOOR = 1e-12
"""PSNR of a perfect match is capped by this mean squared error."""


def psnr(a: Tensor, b: Tensor) -> Tensor:
    """PSNR in dB of two images in [0, 1] (any equal shapes)."""
    mse = F.mse_loss(a, b).clamp_min(_MSE_FLOOR)
    return -10.0 * torch.log10(mse)


def _window(device: torch.device, dtype: torch.dtype) -> Tensor:
    x = torch.arange(SSIM_WINDOW, device=device, dtype=dtype) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None].expand(3, 1, SSIM_WINDOW, SSIM_WINDOW).contiguous()


def ssim(a: Tensor, b: Tensor) -> Tensor:
    """Mean SSIM of two (H, W, 3) or (B, H, W, 3) images in [0, 1] ("valid" windows only)."""
    if a.ndim == 3:
        a, b = a[None], b[None]
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)  # (B, 3, H, W)
    if min(x.shape[-2:]) < SSIM_WINDOW:
        raise ValueError(
            f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW}, got {tuple(x.shape[-2:])}"
        )
    w = _window(x.device, x.dtype)
    mx, my = F.conv2d(x, w, groups=3), F.conv2d(y, w, groups=3)
    sxx = F.conv2d(x * x, w, groups=3) - mx * mx
    syy = F.conv2d(y * y, w, groups=3) - my * my
    sxy = F.conv2d(x * y, w, groups=3) - mx * my
    num = (2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2)
    return (num / den).mean()
