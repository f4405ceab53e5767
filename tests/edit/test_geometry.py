"""Quaternions, SH rotation and oriented boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from realm.edit._geometry import (
    matrix_to_quat,
    oriented_box,
    parse_up_axis,
    quat_multiply,
    quat_to_matrix,
    rotate_sh,
    rotate_sh_degree1,
    transform_gaussians_affine,
    transform_gaussians_rigid_scale,
)
from realm.errors import ConfigError
from realm.render._sh import eval_sh as _eval


def eval_sh(sh, d):
    return _eval(int(round(sh.shape[1] ** 0.5)) - 1, d, sh)


def _random_rotation(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    return quat_to_matrix(q)


def test_quat_matrix_round_trip_and_product():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(200, 4, generator=g, dtype=torch.float64)
    r = quat_to_matrix(q)
    assert torch.allclose(
        r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(r), torch.ones(200, dtype=torch.float64))
    q2 = matrix_to_quat(r)
    qn = q / q.norm(dim=-1, keepdim=True)
    assert torch.allclose(q2.abs(), qn.abs(), atol=1e-10)  # same up to sign
    assert torch.allclose(quat_to_matrix(q2), r, atol=1e-10)
    a, b = q[:100], q[100:]
    assert torch.allclose(
        quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-10
    )


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotated_sh_shows_rotated_colour(degree):
    """A Gaussian rotated by R shows towards d the colour it showed towards R^T d."""
    k = (degree + 1) ** 2
    g = torch.Generator().manual_seed(degree)
    sh = torch.randn(50, k, 3, generator=g, dtype=torch.float64)
    r = _random_rotation(10 + degree)
    d = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    rotated = rotate_sh(sh, r)
    assert torch.allclose(eval_sh(rotated, d), eval_sh(sh, d @ r), atol=1e-10)  # d @ r = R^T d
    assert torch.equal(rotated[:, 0], sh[:, 0])
    # the rotation does not change the energy of any band
    for band in range(1, degree + 1):
        sl = slice(band * band, (band + 1) ** 2)
        assert torch.allclose(rotated[:, sl].norm(dim=1), sh[:, sl].norm(dim=1), atol=1e-10)


def test_degree1_closed_form_matches_general():
    g = torch.Generator().manual_seed(3)
    sh = torch.randn(20, 4, 3, generator=g, dtype=torch.float64)
    r = _random_rotation(4)
    assert torch.allclose(rotate_sh_degree1(sh[:, 1:4], r), rotate_sh(sh, r)[:, 1:4], atol=1e-10)
    # a rotation by 90 degrees about z maps x -> y: a lobe towards +x must now point to +y
    rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    lobe = torch.zeros(1, 4, 3, dtype=torch.float64)
    lobe[0, 3] = -1.0  # coefficient of -C1*x: colour grows towards +x
    out = rotate_sh(lobe, rz)
    ex, ey = (
        torch.tensor([[1.0, 0, 0]], dtype=torch.float64),
        torch.tensor([[0, 1.0, 0]], dtype=torch.float64),
    )
    assert eval_sh(out, ey)[0, 0] > 0.4 and abs(float(eval_sh(out, ex)[0, 0])) < 1e-12


def test_rigid_scale_transform_moves_covariances():
    g = torch.Generator().manual_seed(5)
    means = torch.randn(30, 3, generator=g, dtype=torch.float64)
    quats = torch.randn(30, 4, generator=g, dtype=torch.float64)
    log_scales = torch.randn(30, 3, generator=g, dtype=torch.float64) * 0.3
    r, t, s = _random_rotation(6), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), 1.7
    m2, q2, l2 = transform_gaussians_rigid_scale(means, quats, log_scales, r, t, s)
    assert torch.allclose(m2, s * means @ r.T + t)

    def cov(q, ls):
        rr = quat_to_matrix(q)
        return rr @ torch.diag_embed(torch.exp(2 * ls)) @ rr.transpose(-1, -2)

    assert torch.allclose(cov(q2, l2), s * s * r @ cov(quats, log_scales) @ r.T, atol=1e-10)
    a = r @ torch.diag(torch.tensor([2.0, 0.5, 1.3], dtype=torch.float64))
    m3, q3, l3 = transform_gaussians_affine(means, quats, log_scales, a, t)
    assert torch.allclose(m3, means @ a.T + t)
    assert torch.allclose(cov(q3, l3), a @ cov(quats, log_scales) @ a.T, atol=1e-10)
    with pytest.raises(ConfigError):
        transform_gaussians_rigid_scale(means, quats, log_scales, r, t, -1.0)


def test_oriented_box_recovers_a_rotated_box():
    rng = np.random.default_rng(0)
    local = rng.uniform(-1, 1, size=(4000, 3)) * np.array([2.0, 0.5, 1.0])  # extents 4 x 1 x 2
    yaw = math.radians(30)
    rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    pts = local @ rot.T + np.array([3.0, -1.0, 2.0])
    box = oriented_box(pts, parse_up_axis("+z"), percentile=0.0)
    assert np.allclose(box.center, [3.0, -1.0, 2.0], atol=0.05)
    assert np.allclose(box.extents, [4.0, 1.0, 2.0], atol=0.05)
    assert abs(abs(box.axes[:, 0] @ rot[:, 0]) - 1) < 1e-3  # major axis along the box's long side
    assert np.isclose(np.linalg.det(box.axes), 1.0)
    assert np.allclose(box.bottom_center, [3.0, -1.0, 1.0], atol=0.05)
    # a few far strays do not move the robust box
    strays = np.array([[30.0, 30.0, 30.0]] * 20)
    robust = oriented_box(np.concatenate([pts, strays]), parse_up_axis("+z"), percentile=2.0)
    assert robust.extents.max() < 4.5


def test_parse_up_axis():
    assert np.array_equal(parse_up_axis("-y"), [0, -1, 0])
    assert np.allclose(parse_up_axis((0, 0, 2)), [0, 0, 1])
    with pytest.raises(ConfigError):
        parse_up_axis("up")
    with pytest.raises(ConfigError):
        parse_up_axis((0, 0, 0))
