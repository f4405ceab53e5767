"""Oriented surface samples of simple shapes, and flat Gaussians made from them.

Every shape is sampled on a (jittered) grid in its own parameter space so that neighbouring samples
are about ``spacing`` metres apart. A sample carries its position, unit normal, a unit tangent ``t1``
(the second tangent is ``t2 = n x t1``), the sample spacing along ``t1`` and ``t2`` (metres) and
texture coordinates ``uv`` in metres along the surface. :func:`flat_gaussians` turns samples into
surfels: means on the surface, two tangent standard deviations proportional to the spacing, a thin
normal axis, and the rotation ``[t1, t2, n]`` as a (w, x, y, z) quaternion.

Local frames: objects are built with +z up and their base on z = 0; lengths are in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Surface:
    """M oriented surface samples (numpy float64).

    Attributes:
        points: (M, 3) positions in metres.
        normals: (M, 3) unit outward normals.
        tangents: (M, 3) unit tangents ``t1`` perpendicular to the normals.
        spacing: (M, 2) sample spacing in metres along ``t1`` and along ``t2 = n x t1``.
        uv: (M, 2) texture coordinates in metres along the surface.
    """

    points: np.ndarray
    normals: np.ndarray
    tangents: np.ndarray
    spacing: np.ndarray
    uv: np.ndarray

    def __post_init__(self) -> None:
        m = self.points.shape[0]
        assert self.points.shape == (m, 3), self.points.shape
        assert self.normals.shape == (m, 3), self.normals.shape
        assert self.tangents.shape == (m, 3), self.tangents.shape
        assert self.spacing.shape == (m, 2), self.spacing.shape
        assert self.uv.shape == (m, 2), self.uv.shape

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def area(self) -> float:
        """Approximate surface area (m^2): the sum of the sample cells."""
        return float(np.prod(self.spacing, axis=1).sum())

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Surface:
        """The samples moved by ``x -> R x + t`` (R a 3x3 rotation)."""
        r = np.asarray(rotation, np.float64)
        t = np.asarray(translation, np.float64)
        return Surface(self.points @ r.T + t, self.normals @ r.T, self.tangents @ r.T, self.spacing, self.uv)

    def select(self, keep: np.ndarray) -> Surface:
        """The samples where the boolean mask ``keep`` (M,) is true."""
        return Surface(
            self.points[keep], self.normals[keep], self.tangents[keep], self.spacing[keep], self.uv[keep]
        )

    @staticmethod
    def concat(surfaces: list[Surface]) -> Surface:
        return Surface(*(np.concatenate([getattr(s, f) for s in surfaces]) for f in _FIELDS))

    @staticmethod
    def empty() -> Surface:
        return Surface(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2))
        )


_FIELDS = ("points", "normals", "tangents", "spacing", "uv")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _cells(length: float, spacing: float) -> int:
    return max(1, int(round(length / spacing)))


# --------------------------------------------------------------------------- primitives
def rect(
    center: np.ndarray,
    u_axis: np.ndarray,
    v_axis: np.ndarray,
    size_u: float,
    size_v: float,
    spacing: float,
    rng: np.random.Generator,
    *,
    jitter: float = 0.3,
) -> Surface:
    """A rectangle of ``size_u`` x ``size_v`` metres centred at ``center`` spanned by the unit axes
    ``u_axis``, ``v_axis``; the normal is ``u_axis x v_axis``. ``jitter`` is the random offset of each
    sample as a fraction of its grid cell. ``uv`` runs from (0, 0) at the (-u, -v) corner."""
    u_axis, v_axis = _unit(np.asarray(u_axis, np.float64)), _unit(np.asarray(v_axis, np.float64))
    nu, nv = _cells(size_u, spacing), _cells(size_v, spacing)
    du, dv = size_u / nu, size_v / nv
    gu, gv = np.meshgrid((np.arange(nu) + 0.5) * du, (np.arange(nv) + 0.5) * dv, indexing="ij")
    gu = gu.ravel() + (rng.random(nu * nv) - 0.5) * jitter * du
    gv = gv.ravel() + (rng.random(nu * nv) - 0.5) * jitter * dv
    m = gu.size
    pts = (
        np.asarray(center, np.float64) + np.outer(gu - size_u / 2, u_axis) + np.outer(gv - size_v / 2, v_axis)
    )
    normal = np.cross(u_axis, v_axis)
    return Surface(
        points=pts,
        normals=np.tile(normal, (m, 1)),
        tangents=np.tile(u_axis, (m, 1)),
        spacing=np.tile([du, dv], (m, 1)),
        uv=np.stack([gu, gv], 1),
    )


BOX_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")


def box(
    size: tuple[float, float, float], spacing: float, rng: np.random.Generator, *, bottom: bool = False
) -> dict[str, Surface]:
    """The faces of an axis-aligned box of ``size`` (sx, sy, sz) metres, centred in x/y, base on
    z = 0, keyed by the outward normal ("+x", ..., "-z"). The hidden bottom is left out unless
    ``bottom``. On the four sides ``uv`` = (along the face, height); on top/bottom (x, y)."""
    sx, sy, sz = size
    ex, ey, ez = np.eye(3)
    faces = {
        "+x": (np.array([sx / 2, 0, sz / 2]), ey, ez, sy, sz),
        "-x": (np.array([-sx / 2, 0, sz / 2]), -ey, ez, sy, sz),
        "+y": (np.array([0, sy / 2, sz / 2]), -ex, ez, sx, sz),
        "-y": (np.array([0, -sy / 2, sz / 2]), ex, ez, sx, sz),
        "+z": (np.array([0, 0, sz]), ex, ey, sx, sy),
        "-z": (np.array([0, 0, 0.0]), ex, -ey, sx, sy),
    }
    return {
        name: rect(c, u, v, su, sv, spacing, rng)
        for name, (c, u, v, su, sv) in faces.items()
        if bottom or name != "-z"
    }


def polyline(*pieces: np.ndarray) -> np.ndarray:
    """Join (P_i, 2) point lists end to end, dropping repeated joints."""
    out = [pieces[0]]
    for p in pieces[1:]:
        out.append(p[1:] if np.allclose(p[0], out[-1][-1]) else p)
    return np.concatenate(out)


def line(p0: tuple[float, float], p1: tuple[float, float]) -> np.ndarray:
    """(2, 2) segment of a lathe profile, points as (r, z)."""
    return np.array([p0, p1], np.float64)


def arc(center: tuple[float, float], radius: float, a0: float, a1: float, n: int = 24) -> np.ndarray:
    """(n+1, 2) circular arc of a lathe profile from angle ``a0`` to ``a1`` (radians, in the r-z plane
    measured from +r towards +z)."""
    a = np.linspace(a0, a1, n + 1)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1)


def lathe(profile: np.ndarray, spacing: float, rng: np.random.Generator, *, jitter: float = 0.3) -> Surface:
    """Surface of revolution about +z of the polyline ``profile`` (P, 2) of (r >= 0, z) points.

    The outward normal is on the right of the direction of travel in the (r, z) half plane: a solid
    is described from its bottom centre outwards, up its side and back in over its top. ``uv`` is
    (angle x largest radius, arc length along the profile), so ``u`` wraps at ``2 pi max(r)``.
    """
    profile = np.asarray(profile, np.float64)
    assert profile.ndim == 2 and profile.shape[1] == 2 and profile.shape[0] >= 2, profile.shape
    seg = np.diff(profile, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-12
    starts, seg, seg_len = profile[:-1][keep], seg[keep], seg_len[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(cum[-1])
    ns = _cells(total, spacing)
    ds = total / ns
    s = (np.arange(ns) + 0.5 + (rng.random(ns) - 0.5) * jitter) * ds
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[k]) / seg_len[k]
    rz = starts[k] + frac[:, None] * seg[k]
    d = seg[k] / seg_len[k, None]
    r_ref = float(profile[:, 0].max())
    chunks = []
    for i in range(ns):
        r, z = rz[i]
        n_theta = max(3, int(round(2 * math.pi * r / spacing))) if r > 0.25 * spacing else 1
        theta = (np.arange(n_theta) + rng.random() + (rng.random(n_theta) - 0.5) * jitter) * (
            2 * math.pi / n_theta
        )
        c, sn = np.cos(theta), np.sin(theta)
        dr, dz = d[i]
        pts = np.stack([r * c, r * sn, np.full(n_theta, z)], 1)
        t_prof = np.stack([dr * c, dr * sn, np.full(n_theta, dz)], 1)
        normals = np.stack([dz * c, dz * sn, np.full(n_theta, -dr)], 1)
        around = 2 * math.pi * r / n_theta if n_theta > 1 else ds
        chunks.append(
            Surface(
                points=pts,
                normals=_unit(normals),
                tangents=_unit(t_prof),
                spacing=np.tile([ds, max(around, 0.25 * ds)], (n_theta, 1)),
                uv=np.stack([theta * r_ref, np.full(n_theta, s[i])], 1),
            )
        )
    return Surface.concat(chunks)


def ellipsoid(
    center: np.ndarray,
    radii: tuple[float, float, float],
    spacing: float,
    rng: np.random.Generator,
    *,
    rotation: np.ndarray | None = None,
) -> Surface:
    """An ellipsoid with semi-axes ``radii`` (in its own frame, rotated by ``rotation``), sampled by a
    Fibonacci lattice of about ``area / spacing^2`` points (randomly spun by ``rng``)."""
    a, b, c = radii
    p = 1.6075
    area = 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    n = max(8, int(round(area / spacing**2)))
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = i * math.pi * (3 - math.sqrt(5)) + rng.random() * 2 * math.pi
    rho = np.sqrt(1 - z**2)
    d = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)
    rad = np.array([a, b, c])
    rot = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    pts = (d * rad) @ rot.T + np.asarray(center, np.float64)
    normals = _unit((d / rad) @ rot.T)
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
    tangents = _unit(np.cross(normals, helper))
    step = math.sqrt(area / n)
    r_mean = float(rad.mean())
    uv = np.stack([np.mod(phi, 2 * math.pi) * r_mean, np.arccos(np.clip(z, -1, 1)) * r_mean], 1)
    return Surface(pts, normals, tangents, np.full((n, 2), step), uv)


def torus_arc(
    major: float,
    minor: float,
    u0: float,
    u1: float,
    spacing: float,
    rng: np.random.Generator,
    *,
    jitter: float = 0.3,
) -> Surface:
    """Part of a torus: its centre circle of radius ``major`` lies in the x-z plane around the origin
    (angle ``u`` from +x towards +z, from ``u0`` to ``u1``), its tube has radius ``minor``."""
    nu = _cells(major * abs(u1 - u0), spacing)
    nv = max(6, _cells(2 * math.pi * minor, spacing))
    du = (u1 - u0) / nu
    u = u0 + (np.arange(nu) + 0.5) * du
    v = np.arange(nv) * (2 * math.pi / nv)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    uu = uu.ravel() + (rng.random(uu.size) - 0.5) * jitter * du
    vv = vv.ravel() + rng.random() * 2 * math.pi
    e_r = np.stack([np.cos(uu), np.zeros_like(uu), np.sin(uu)], 1)
    e_y = np.array([0, 1.0, 0])
    normals = np.cos(vv)[:, None] * e_r + np.sin(vv)[:, None] * e_y
    pts = major * e_r + minor * normals
    tangents = np.stack([-np.sin(uu), np.zeros_like(uu), np.cos(uu)], 1)
    along = np.abs(du) * (major + minor * np.cos(vv))
    spacing_ = np.stack([np.maximum(along, 0.2 * spacing), np.full(uu.size, 2 * math.pi * minor / nv)], 1)
    return Surface(pts, normals, tangents, spacing_, np.stack([uu * major, vv * minor], 1))


# --------------------------------------------------------------------------- surfels
def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotation matrices -> (M, 4) unit quaternions (w, x, y, z) with w >= 0."""
    m = r.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack(
        [
            np.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], 1),
            np.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                1,
            ),
            np.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                1,
            ),
            np.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
                ],
                1,
            ),
        ],
        1,
    )  # (M, 4 candidates, 4): candidate k is 4 q_k q, best conditioned where |q_k| is largest
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)
    best = np.argmax(diag, axis=1)
    q = cand[np.arange(len(m)), best]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def flat_gaussians(
    surf: Surface, *, tangent_scale: float, normal_scale: float, min_thickness: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surfels of ``surf``: means (M, 3), quats (M, 4) wxyz, log_scales (M, 3).

    The tangent standard deviations are ``tangent_scale`` x the sample spacing along each tangent;
    the normal one is ``max(min_thickness, normal_scale x the smaller spacing)`` (metres).
    """
    n = _unit(surf.normals)
    t1 = _unit(surf.tangents - (surf.tangents * n).sum(1, keepdims=True) * n)
    t2 = np.cross(n, t1)
    rot = np.stack([t1, t2, n], axis=2)  # columns: local x, y, z axes
    sig_t = tangent_scale * surf.spacing
    sig_n = np.maximum(min_thickness, normal_scale * surf.spacing.min(1))
    scales = np.concatenate([sig_t, sig_n[:, None]], 1)
    return surf.points.copy(), rotmat_to_quat(rot), np.log(scales)
