"""Real spherical harmonics in gsplat's basis (degrees 0..3) and the SH -> RGB convention.

The basis and its ordering are those of gsplat (``gsplat.cuda._torch_impl._eval_sh_bases_fast``,
Sloan 2013): index 0 is the DC term, then per degree l the orders m = -l..l. Colours follow
``gsplat.rendering.rasterization``: ``rgb = clamp_min(sum_k basis_k * coeff_k + 0.5, 0)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

SH_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, 0.31539156525252005, 0.5462742152960396)
_C3 = (0.5900435899266435, 2.890611442640554, 0.4570457994644658, 0.3731763325901154, 1.445305721320277)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Evaluate the (degree+1)^2 real SH basis functions at unit directions.

    Args:
        degree: 0..3.
        dirs: (..., 3) unit vectors.

    Returns:
        (..., (degree+1)^2) basis values, DC first.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree {degree} is not in 0..3")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            _C2[0] * x * y,
            -_C2[0] * y * z,
            _C2[1] * (3.0 * zz - 1.0),
            -_C2[0] * x * z,
            _C2[2] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            -_C3[0] * y * (3.0 * xx - yy),
            _C3[1] * x * y * z,
            -_C3[2] * y * (5.0 * zz - 1.0),
            _C3[3] * z * (5.0 * zz - 3.0),
            -_C3[2] * x * (5.0 * zz - 1.0),
            _C3[4] * z * (xx - yy),
            -_C3[0] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Raw SH value (no +0.5, no clamp) of ``coeffs`` in direction ``dirs``.

    Args:
        degree: degree to use (0..3); only the first (degree+1)^2 coefficients are read.
        dirs: (..., 3) directions (need not be unit length; normalised here like gsplat).
        coeffs: (..., K, 3) with K >= (degree+1)^2.

    Returns:
        (..., 3).
    """
    k = (degree + 1) ** 2
    assert coeffs.shape[-1] == 3 and coeffs.shape[-2] >= k, coeffs.shape
    basis = sh_basis(degree, F.normalize(dirs, p=2, dim=-1))  # (..., k)
    return (basis[..., None] * coeffs[..., :k, :]).sum(dim=-2)


def sh_to_rgb(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """gsplat's colour convention: ``clamp_min(eval_sh + 0.5, 0)``; (..., 3)."""
    return torch.clamp_min(eval_sh(degree, dirs, coeffs) + 0.5, 0.0)
