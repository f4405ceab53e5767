"""Surface samplers and surfels: sample density, outward normals, quaternions along the normals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from realm.sim._catalog import CATEGORIES, build_parts, draw_spec
from realm.sim._shapes import (
    arc,
    box,
    ellipsoid,
    flat_gaussians,
    lathe,
    line,
    polyline,
    rect,
    rotmat_to_quat,
    torus_arc,
)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], 1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], 1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1),
        ],
        1,
    )


def test_rotmat_to_quat_round_trip():
    g = np.random.default_rng(0)
    q = g.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    back = rotmat_to_quat(quat_to_rotmat(q))
    np.testing.assert_allclose(back, q, atol=1e-10)


def test_sphere_lathe_normals_point_outwards_and_area_matches():
    r = 0.05
    s = lathe(arc((0.0, r), r, -math.pi / 2, math.pi / 2, 64), 0.004, np.random.default_rng(1))
    radial = s.points - np.array([0, 0, r])
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), r, rtol=0.01)
    cos = (radial / np.linalg.norm(radial, axis=1, keepdims=True) * s.normals).sum(1)
    assert cos.min() > 0.99
    assert abs(s.area - 4 * math.pi * r**2) / (4 * math.pi * r**2) < 0.05
    assert abs(len(s) - 4 * math.pi * r**2 / 0.004**2) / len(s) < 0.15


def test_open_cylinder_inner_wall_faces_the_axis():
    g = np.random.default_rng(2)
    # mug-like: outer wall up, rim over, inner wall down
    s = lathe(
        polyline(
            line((0.04, 0.0), (0.04, 0.1)), line((0.04, 0.1), (0.035, 0.1)), line((0.035, 0.1), (0.035, 0.0))
        ),
        0.003,
        g,
    )
    rxy = np.hypot(s.points[:, 0], s.points[:, 1])
    radial = s.points[:, :2] / rxy[:, None]
    dot = (radial * s.normals[:, :2]).sum(1)
    outer, inner = (rxy > 0.0399) & (s.points[:, 2] < 0.099), (rxy < 0.0351) & (s.points[:, 2] < 0.099)
    assert outer.sum() > 100 and inner.sum() > 100
    assert dot[outer].min() > 0.99 and dot[inner].max() < -0.99


def test_rect_box_ellipsoid_torus_counts_follow_spacing():
    g = np.random.default_rng(3)
    r = rect(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0.2, 0.1, 0.01, g)
    assert len(r) == 200 and np.allclose(r.normals, [0, 0, 1])
    faces = box((0.1, 0.2, 0.3), 0.01, g)
    assert set(faces) == {"+x", "-x", "+y", "-y", "+z"}  # bottom left out
    for name, f in faces.items():
        axis = "xyz".index(name[1])
        sign = 1.0 if name[0] == "+" else -1.0
        assert np.allclose(f.normals[:, axis], sign)
    e = ellipsoid(np.zeros(3), (0.05, 0.05, 0.05), 0.005, g)
    assert abs(len(e) - 4 * math.pi * 0.05**2 / 0.005**2) < 5
    t = torus_arc(0.03, 0.006, 0.0, 2 * math.pi, 0.002, g)
    assert abs(t.area - 4 * math.pi**2 * 0.03 * 0.006) / t.area < 0.1


def test_flat_gaussians_are_thin_along_the_normal():
    g = np.random.default_rng(4)
    s = ellipsoid(np.array([0.1, 0.2, 0.3]), (0.04, 0.03, 0.02), 0.004, g)
    means, quats, log_scales = flat_gaussians(s, tangent_scale=0.6, normal_scale=0.1, min_thickness=1e-4)
    rot = quat_to_rotmat(quats)
    np.testing.assert_allclose(np.abs((rot[:, :, 2] * s.normals).sum(1)), 1.0, atol=1e-9)
    scales = np.exp(log_scales)
    assert np.all(scales[:, 2] < 0.25 * scales[:, :2].min(1))
    np.testing.assert_allclose(means, s.points)


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_every_category_builds_a_grounded_coloured_object(category):
    g = np.random.default_rng(5)
    spec = draw_spec(category, CATEGORIES[category].colors[0], g)
    parts = build_parts(spec, 0.004, g)
    pts = np.concatenate([p.surface.points for p in parts])
    cols = np.concatenate([p.colors for p in parts])
    assert len(pts) > 50
    assert abs(pts[:, 2].min()) < 1e-9  # rests on z = 0
    assert 0.01 < pts[:, 2].max() < 0.45  # a tabletop-sized thing
    assert cols.min() >= 0 and cols.max() <= 1
    for p in parts:
        np.testing.assert_allclose(np.linalg.norm(p.surface.normals, axis=1), 1.0, atol=1e-9)
