"""EWA projection of 3D Gaussians to the image plane, following gsplat's pinhole kernel
(``projection_ewa_3dgs_fused_fwd_kernel`` in gsplat 1.5, mirrored by ``_torch_impl._fully_fused_projection``).

Everything here is plain differentiable PyTorch on any device.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0
"""Contributions (and whole Gaussians) with opacity/alpha below this are skipped, as in gsplat."""

MAX_EXTEND = 3.33
"""Bounding-box half-size in standard deviations (gsplat's ``extend``), before the opacity-aware bound."""

FOV_CLAMP_MARGIN = 0.3
"""The Jacobian is evaluated at x/z, y/z clamped to the image extent plus this fraction of tan(fov/2)."""


@dataclass(frozen=True)
class Projection:
    """Per-camera screen-space Gaussians (C cameras, N Gaussians).

    Attributes:
        means2d: (C, N, 2) pixel coordinates (x right, y down; pixel centres at +0.5).
        conics: (C, N, 3) upper triangle (a, b, c) of the inverse 2D covariance in pixels^-2.
        depths: (C, N) camera-space z.
        opacities: (C, N) opacities (times the antialiasing compensation when enabled).
        radii: (C, N, 2) int32 half-sizes in pixels of the bounding box (x, y); 0 where culled.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    opacities: Tensor
    radii: Tensor

    @property
    def visible(self) -> Tensor:
        """(C, N) bool: passed near/far, determinant, opacity and off-screen culling."""
        return (self.radii > 0).all(dim=-1)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """(..., 4) wxyz quaternions (any norm) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = F.normalize(quats, p=2, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quats.shape[:-1], 3, 3)


def world_to_camera(means: Tensor, viewmats: Tensor) -> Tensor:
    """(N, 3) world points -> (C, N, 3) camera coordinates with (C, 4, 4) world-to-camera matrices."""
    rot, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return torch.einsum("cij,nj->cni", rot, means) + t[:, None, :]


def project_points(means: Tensor, viewmats: Tensor, Ks: Tensor) -> tuple[Tensor, Tensor]:
    """Pinhole projection of (N, 3) points: pixel coords (C, N, 2) and camera z (C, N). No culling."""
    pc = world_to_camera(means, viewmats)
    z = pc[..., 2]
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    uv = torch.stack([fx * pc[..., 0] / z + cx, fy * pc[..., 1] / z + cy], dim=-1)
    return uv, z


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    eps2d: float = 0.3,
    near: float = 0.01,
    far: float = 1e10,
    antialiased: bool = False,
) -> Projection:
    """EWA-project N Gaussians into C pinhole cameras of one size, gsplat's way.

    Args:
        means: (N, 3) world positions; quats (N, 4) wxyz; scales (N, 3) linear std devs;
            opacities (N,) in [0, 1].
        viewmats: (C, 4, 4) OpenCV world-to-camera; Ks: (C, 3, 3) pixel intrinsics.
        width, height: image size in pixels.
        eps2d: low-pass variance (pixels^2) added to the 2D covariance diagonal.
        near, far: camera-z culling planes (Gaussians with z < near or z > far are culled).
        antialiased: multiply opacities by sqrt(det(cov2d) / det(cov2d + eps2d I)) (gsplat's
            ``rasterize_mode="antialiased"``).
    """
    n, c = means.shape[0], viewmats.shape[0]
    assert means.shape == (n, 3) and quats.shape == (n, 4) and scales.shape == (n, 3), (
        means.shape,
        quats.shape,
        scales.shape,
    )
    assert opacities.shape == (n,), opacities.shape
    assert viewmats.shape == (c, 4, 4) and Ks.shape == (c, 3, 3), (viewmats.shape, Ks.shape)

    rot = viewmats[:, :3, :3]  # (C, 3, 3)
    pc = world_to_camera(means, viewmats)  # (C, N, 3)
    factor = quat_to_rotmat(quats) * scales[..., None, :]  # (N, 3, 3): world covariance = F F^T

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # (C, 1)
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    x, y, z = pc.unbind(-1)  # (C, N)
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + FOV_CLAMP_MARGIN * tan_fovx
    lim_x_neg = cx / fx + FOV_CLAMP_MARGIN * tan_fovx
    lim_y_pos = (height - cy) / fy + FOV_CLAMP_MARGIN * tan_fovy
    lim_y_neg = cy / fy + FOV_CLAMP_MARGIN * tan_fovy
    rz = 1.0 / z
    tx = z * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    # Jacobian J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]]; cov2d = J rot F (J rot F)^T, the
    # products written out (batched 3x3 matrix products are some 10x slower on the CPU)
    jr0 = (fx * rz)[..., None] * rot[:, None, 0] - (fx * tx * rz * rz)[..., None] * rot[
        :, None, 2
    ]  # (C, N, 3)
    jr1 = (fy * rz)[..., None] * rot[:, None, 1] - (fy * ty * rz * rz)[..., None] * rot[:, None, 2]
    a0 = sum(jr0[..., k, None] * factor[:, k] for k in range(3))  # (C, N, 3): row 0 of J rot F
    a1 = sum(jr1[..., k, None] * factor[:, k] for k in range(3))
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # (C, N, 2)

    c00, c01, c11 = (a0 * a0).sum(-1), (a0 * a1).sum(-1), (a1 * a1).sum(-1)
    c10 = c01
    det_orig = c00 * c11 - c01 * c10
    c00, c11 = c00 + eps2d, c11 + eps2d
    det = c00 * c11 - c01 * c10
    safe_det = torch.where(det > 0, det, torch.ones_like(det))
    conics = torch.stack([c11 / safe_det, -0.5 * (c01 + c10) / safe_det, c00 / safe_det], dim=-1)

    opac = opacities[None, :].expand(c, n)
    if antialiased:
        opac = opac * torch.sqrt(torch.clamp_min(det_orig / safe_det, 0.0))

    with torch.no_grad():
        ok = (z >= near) & (z <= far) & (det > 0) & (opac >= ALPHA_THRESHOLD)
        extend = torch.clamp_max(
            torch.sqrt(2.0 * torch.log(torch.clamp_min(opac, ALPHA_THRESHOLD) / ALPHA_THRESHOLD)), MAX_EXTEND
        )
        rx = torch.ceil(extend * torch.sqrt(torch.clamp_min(c00, 0.0)))
        ry = torch.ceil(extend * torch.sqrt(torch.clamp_min(c11, 0.0)))
        ok &= (rx > 0) | (ry > 0)
        mx, my = means2d[..., 0], means2d[..., 1]
        ok &= (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        ok &= torch.isfinite(mx) & torch.isfinite(my)
        radii = torch.where(ok[..., None], torch.stack([rx, ry], dim=-1), 0.0).to(torch.int32)
    return Projection(means2d=means2d, conics=conics, depths=z, opacities=opac, radii=radii)
