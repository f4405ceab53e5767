"""Rigid/affine maths for moving Gaussians: quaternions, SH rotation, oriented bounding boxes.

Conventions: quaternions are (w, x, y, z) (Hamilton product); rotation matrices act on column vectors
(``p_world = R @ p_local``); SH coefficients are (N, K, 3) in gsplat's real basis, ``K = (d+1)^2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from realm.errors import ConfigError
from realm.render import quat_to_rotmat as quat_to_matrix
from realm.render import sh_basis

# ---------------------------------------------------------------------------------------------- quaternions


def matrix_to_quat(m: Tensor) -> Tensor:
    """(..., 3, 3) proper rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0.

    Shepperd's method: picks the numerically largest of w, x, y, z per matrix.
    """
    assert m.shape[-2:] == (3, 3), m.shape
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    t = torch.stack([m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22], -1)
    best = t.argmax(-1)
    s = torch.sqrt((1.0 + t.gather(-1, best[:, None])[:, 0]).clamp_min(1e-12)) * 2.0  # 4 * |component|
    q = torch.empty(m.shape[0], 4, dtype=m.dtype, device=m.device)
    r = m
    cands = [
        torch.stack(
            [
                s / 4,
                (r[:, 2, 1] - r[:, 1, 2]) / s,
                (r[:, 0, 2] - r[:, 2, 0]) / s,
                (r[:, 1, 0] - r[:, 0, 1]) / s,
            ],
            -1,
        ),
        torch.stack(
            [
                (r[:, 2, 1] - r[:, 1, 2]) / s,
                s / 4,
                (r[:, 0, 1] + r[:, 1, 0]) / s,
                (r[:, 0, 2] + r[:, 2, 0]) / s,
            ],
            -1,
        ),
        torch.stack(
            [
                (r[:, 0, 2] - r[:, 2, 0]) / s,
                (r[:, 0, 1] + r[:, 1, 0]) / s,
                s / 4,
                (r[:, 1, 2] + r[:, 2, 1]) / s,
            ],
            -1,
        ),
        torch.stack(
            [
                (r[:, 1, 0] - r[:, 0, 1]) / s,
                (r[:, 0, 2] + r[:, 2, 0]) / s,
                (r[:, 1, 2] + r[:, 2, 1]) / s,
                s / 4,
            ],
            -1,
        ),
    ]
    for i, c in enumerate(cands):
        sel = best == i
        q[sel] = c[sel]
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    q = q / q.norm(dim=-1, keepdim=True)
    return q.reshape(*batch, 4)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of (..., 4) wxyz quaternions (rotation ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


# ---------------------------------------------------------------------------------------------- SH rotation


def sh_rotation_matrix(rotation: Tensor, degree: int) -> Tensor:
    """(K, K) block-diagonal matrix ``M`` with ``sh_rotated[n] = M @ sh[n]`` (per colour channel).

    A Gaussian rotated by ``R`` must show, towards world direction ``d``, the colour it showed towards
    ``R^T d``. Each band l spans a rotation-invariant space, so ``Y_l(R^T d) = D_l Y_l(d)`` for a
    (2l+1)^2 matrix ``D_l`` and the rotated coefficients are ``D_l^T c``. ``D_l`` is solved exactly
    (least squares, float64) from the basis sampled at a fixed set of well-spread directions.
    """
    assert rotation.shape == (3, 3), rotation.shape
    r = rotation.detach().to("cpu", torch.float64)
    k = (degree + 1) ** 2
    m = torch.zeros(k, k, dtype=torch.float64)
    m[0, 0] = 1.0
    if degree == 0:
        return m.to(rotation)
    dirs = _fibonacci_sphere(64)  # (64, 3) float64: more than the 7 needed by degree 3
    a = sh_basis(degree, dirs)  # (P, K)
    b = sh_basis(degree, dirs @ r)  # rows are (R^T d)^T = d^T R
    for band in range(1, degree + 1):
        sl = slice(band * band, (band + 1) * (band + 1))
        # rows of b are (D_l a)^T = a^T D_l^T, so solving a X = b gives X = D_l^T, and c' = X c
        m[sl, sl] = torch.linalg.lstsq(a[:, sl], b[:, sl]).solution
    return m.to(rotation)


def rotate_sh_degree1(sh1: Tensor, rotation: Tensor) -> Tensor:
    """Closed form for the degree-1 band: (N, 3 coeffs, 3 channels) -> rotated.

    The band-1 part of gsplat's colour is ``C1 * (-c_y y + c_z z - c_x x) = C1 * v . d`` with
    ``v = (-c_x, -c_y, c_z)`` (coefficients stored in order (y, z, x)); rotating the Gaussian maps
    ``v -> R v``.
    """
    assert sh1.shape[-2:] == (3, 3), sh1.shape
    cy, cz, cx = sh1.unbind(-2)  # each (N, 3 channels)
    v = torch.stack([-cx, -cy, cz], -2)  # (N, 3 xyz, 3 channels)
    v = torch.einsum("ij,njc->nic", rotation.to(sh1), v)
    return torch.stack([-v[:, 1], v[:, 2], -v[:, 0]], -2)


def rotate_sh(sh: Tensor, rotation: Tensor) -> Tensor:
    """Rotate every Gaussian's SH (N, K, 3) by one world rotation (3, 3); DC is unchanged."""
    degree = int(round(math.sqrt(sh.shape[1]))) - 1
    if degree == 0:
        return sh.clone()
    m = sh_rotation_matrix(rotation, degree).to(sh)
    return torch.einsum("kj,njc->nkc", m, sh)


def _fibonacci_sphere(n: int) -> Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return torch.stack(
        [torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1
    )


# ---------------------------------------------------------------------------------------------- up axis, OBB

_AXES = {"x": 0, "y": 1, "z": 2}


def parse_up_axis(up: str | tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """``"+z"``, ``"-y"``, ... or a 3-vector -> unit (3,) float64 world up vector."""
    if isinstance(up, str):
        s = up.strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        s = s.lstrip("+-")
        if s not in _AXES:
            raise ConfigError(f"up axis {up!r} is not one of +x -x +y -y +z -z or a 3-vector")
        v = np.zeros(3)
        v[_AXES[s]] = sign
        return v
    v = np.asarray(up, np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-9:
        raise ConfigError(f"up axis {up!r} is not a non-zero finite 3-vector")
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class OrientedBox:
    """A gravity-aligned oriented box.

    Attributes:
        center: (3,) world centre of the box.
        axes: (3, 3) columns = (major horizontal, minor horizontal, up) unit vectors; right-handed
            (``det = +1``), so ``axes`` is a rotation local -> world.
        extents: (3,) full side lengths along ``axes`` (world units).
    """

    center: np.ndarray
    axes: np.ndarray
    extents: np.ndarray

    @property
    def bottom_center(self) -> np.ndarray:
        """(3,) centre of the box's bottom face (along -up)."""
        return self.center - 0.5 * self.extents[2] * self.axes[:, 2]

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.extents))


def oriented_box(
    points: np.ndarray,
    up: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    percentile: float = 2.0,
) -> OrientedBox:
    """Gravity-aligned OBB of ``points`` (M, 3): yaw from a (weighted) PCA of the horizontal coordinates,
    extents from the ``percentile`` .. ``100 - percentile`` range along each axis (robust to strays).

    The major axis' sign is chosen so the third moment of the projections is >= 0 (then the same shape
    gives the same frame wherever it stands); ``minor = up x major``.
    """
    points = np.asarray(points, np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    if points.shape[0] < 3:
        raise ConfigError(f"an oriented box needs at least 3 points, got {points.shape[0]}")
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    w = np.ones(len(points)) if weights is None else np.clip(np.asarray(weights, np.float64), 0, None)
    if w.sum() <= 0:
        w = np.ones(len(points))
    w = w / w.sum()
    # any horizontal basis
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    mean = (w[:, None] * points).sum(0)
    h = np.stack([(points - mean) @ e1, (points - mean) @ e2], 1)  # (M, 2)
    cov = (w[:, None, None] * h[:, :, None] * h[:, None, :]).sum(0)
    evals, evecs = np.linalg.eigh(cov)
    major2 = evecs[:, int(np.argmax(evals))]
    major = major2[0] * e1 + major2[1] * e2
    proj = (points - mean) @ major
    if (w * proj**3).sum() < 0:
        major = -major
    minor = np.cross(up, major)
    axes = np.stack([major, minor, up], 1)
    local = points @ axes  # (M, 3) coordinates along the axes
    lo = np.percentile(local, percentile, axis=0)
    hi = np.percentile(local, 100.0 - percentile, axis=0)
    center = axes @ ((lo + hi) / 2)
    return OrientedBox(center=center, axes=axes, extents=np.maximum(hi - lo, 1e-9))


# ---------------------------------------------------------------------------------------------- transforms


def transform_gaussians_rigid_scale(
    means: Tensor, quats: Tensor, log_scales: Tensor, rotation: Tensor, translation: Tensor, scale: float
) -> tuple[Tensor, Tensor, Tensor]:
    """``p -> scale * R p + t`` applied to Gaussians: means moved, quats pre-multiplied by R's
    quaternion, log-scales shifted by ``log(scale)``."""
    assert rotation.shape == (3, 3) and translation.shape == (3,), (rotation.shape, translation.shape)
    if not scale > 0:
        raise ConfigError(f"scale {scale} must be > 0")
    r = rotation.to(means)
    new_means = scale * means @ r.T + translation.to(means)
    qr = matrix_to_quat(r[None])[0]
    new_quats = quat_multiply(qr.expand_as(quats), quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12))
    return new_means, new_quats, log_scales + math.log(scale)


def transform_gaussians_affine(
    means: Tensor, quats: Tensor, log_scales: Tensor, linear: Tensor, translation: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """``p -> A p + t`` for a general invertible ``A`` (e.g. non-uniform scaling): the covariance
    ``A R S^2 R^T A^T`` is re-factored by an eigen-decomposition into new rotations and scales."""
    assert linear.shape == (3, 3) and translation.shape == (3,), (linear.shape, translation.shape)
    a = linear.to(torch.float64)
    if torch.linalg.det(a) <= 0:
        raise ConfigError("affine transform of Gaussians needs a linear part with a positive determinant")
    r = quat_to_matrix(quats.to(torch.float64))  # (N, 3, 3)
    s2 = torch.exp(2 * log_scales.to(torch.float64))  # (N, 3)
    cov = r @ torch.diag_embed(s2) @ r.transpose(-1, -2)
    cov = a @ cov @ a.T
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(cov)
    det = torch.linalg.det(evecs)
    evecs[:, :, 2] *= torch.where(det < 0, -1.0, 1.0)[:, None].to(evecs)
    new_quats = matrix_to_quat(evecs)
    new_log_scales = 0.5 * torch.log(evals.clamp_min(1e-30))
    new_means = means.to(torch.float64) @ a.T + translation.to(torch.float64)
    return new_means.to(means), new_quats.to(quats), new_log_scales.to(log_scales)
