"""Where things go: the room, the table, collision-free object placement and the capture cameras.

World frame: metres, +z up, the floor on z = 0, the table centred on the origin. Objects are placed
on a support (the table top, or the floor around the table) by their 2D footprint -- the projection of
their surface samples onto the support plane -- so that no two footprints come closer than a gap; as
all objects on one support stand on the same plane this makes them physically disjoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from realm.errors import ConfigError
from realm.scene import Cameras, look_at
from realm.sim import _textures as tx
from realm.sim._catalog import Part
from realm.sim._shapes import box, rect

WALL_COLORS = (
    (0.86, 0.84, 0.78),
    (0.80, 0.82, 0.80),
    (0.74, 0.80, 0.84),
    (0.86, 0.80, 0.70),
    (0.70, 0.76, 0.66),
)
FLOOR_WOODS = ((0.55, 0.36, 0.20), (0.66, 0.47, 0.28), (0.42, 0.28, 0.17), (0.72, 0.58, 0.40))
TABLE_WOODS = ((0.60, 0.40, 0.22), (0.36, 0.22, 0.12), (0.78, 0.64, 0.46), (0.92, 0.92, 0.9))


@dataclass
class Piece:
    """A non-object instance (room surface or furniture) as coloured parts in world coordinates."""

    name: str
    category: str
    kind: str  # "room" | "furniture"
    parts: list[Part]


@dataclass
class Table:
    """The table: top rectangle (half extents, metres) and height of its top surface."""

    half_x: float
    half_y: float
    top_z: float


@dataclass
class Rug:
    half_x: float
    half_y: float
    z: float


def _pick(rng: np.random.Generator, options: tuple) -> np.ndarray:
    return np.array(options[int(rng.integers(len(options)))], np.float64)


def build_room(
    rng: np.random.Generator,
    *,
    size: float,
    wall_height: float,
    floor_spacing: float,
    wall_spacing: float,
    furniture_spacing: float,
) -> tuple[list[Piece], Table, Rug]:
    """Floor, four walls (one with a window), a rug, a table and a painting."""
    ex, ey, ez = np.eye(3)
    h = size / 2
    pieces: list[Piece] = []

    table = Table(
        half_x=rng.uniform(0.45, 0.58), half_y=rng.uniform(0.32, 0.4), top_z=rng.uniform(0.72, 0.78)
    )
    rug = Rug(
        half_x=table.half_x + rng.uniform(0.35, 0.6), half_y=table.half_y + rng.uniform(0.35, 0.6), z=0.012
    )

    floor = rect(np.zeros(3), ex, ey, size, size, floor_spacing, rng)
    # the floor under the rug is never seen: leave it out (no depth-sorting fights with the rug)
    hidden = (np.abs(floor.points[:, 0]) < rug.half_x) & (np.abs(floor.points[:, 1]) < rug.half_y)
    floor = floor.select(~hidden)
    wood = _pick(rng, FLOOR_WOODS)
    board_w = rng.uniform(0.12, 0.2)
    pieces.append(
        Piece(
            "floor",
            "floor",
            "room",
            [Part(floor, tx.planks(floor.uv, wood, rng, width=board_w, length=rng.uniform(0.9, 1.5)))],
        )
    )

    wall_col = _pick(rng, WALL_COLORS)
    # (name, centre of the wall's base line, direction along the wall, inward normal)
    walls = [
        ("wall_north", np.array([0, h, 0.0]), ex, -ey),
        ("wall_east", np.array([h, 0, 0.0]), -ey, -ex),
        ("wall_south", np.array([0, -h, 0.0]), -ex, ey),
        ("wall_west", np.array([-h, 0, 0.0]), ey, ex),
    ]
    window_wall = int(rng.integers(4))
    painting_wall = (window_wall + 1 + int(rng.integers(3))) % 4
    # window: (centre along the wall, bottom height, width, height); painting: (centre, centre height, w, h)
    window = (
        rng.uniform(-0.2, 0.2) * size,
        rng.uniform(1.0, 1.2),
        rng.uniform(1.0, 1.6),
        rng.uniform(0.9, 1.2),
    )
    painting = (
        rng.uniform(-0.25, 0.25) * size,
        rng.uniform(1.35, 1.6),
        rng.uniform(0.6, 1.0),
        rng.uniform(0.45, 0.7),
    )
    for i, (name, base, along, inward) in enumerate(walls):
        surf = rect(base + ez * wall_height / 2, along, ez, size, wall_height, wall_spacing, rng)
        u = surf.uv[:, 0] - size / 2  # position along the wall from its middle
        parts = []
        if i == window_wall:  # a bright window with a frame; the wall behind it is cut out
            c_u, z0, w_u, w_v = window
            surf = surf.select(
                ~(
                    (np.abs(u - c_u) < w_u / 2 - wall_spacing / 2)
                    & (surf.uv[:, 1] > z0 + wall_spacing / 2)
                    & (surf.uv[:, 1] < z0 + w_v - wall_spacing / 2)
                )
            )
            pane = rect(
                base + along * c_u + ez * (z0 + w_v / 2) + 0.005 * inward,
                along,
                ez,
                w_u,
                w_v,
                wall_spacing * 0.5,
                rng,
            )
            glass = tx.mix(np.array([0.78, 0.88, 0.98]), np.array([0.95, 0.97, 1.0]), pane.uv[:, 1] / w_v)
            frame = (np.minimum(pane.uv[:, 0], w_u - pane.uv[:, 0]) < 0.05) | (
                np.minimum(pane.uv[:, 1], w_v - pane.uv[:, 1]) < 0.05
            )
            frame |= np.abs(pane.uv[:, 0] - w_u / 2) < 0.025
            glass[frame] = np.array([0.95, 0.95, 0.93])
            parts.append(Part(pane, glass, shaded=False))
        if i == painting_wall:
            c_u, c_z, pw, ph = painting
            surf = surf.select(
                ~(
                    (np.abs(u - c_u) < pw / 2 - wall_spacing / 2)
                    & (np.abs(surf.uv[:, 1] - c_z) < ph / 2 - wall_spacing / 2)
                )
            )
        col = tx.plain(surf.uv, wall_col, rng, variation=0.04, scale=0.6)
        col[surf.uv[:, 1] < 0.09] = np.array([0.93, 0.93, 0.9])  # skirting board
        pieces.append(Piece(name, "wall", "room", [Part(surf, col), *parts]))

    rug_s = rect(
        np.array([0, 0, rug.z]), ex, ey, 2 * rug.half_x, 2 * rug.half_y, furniture_spacing * 1.5, rng
    )
    c0, c1 = (
        _pick(rng, ((0.55, 0.12, 0.12), (0.16, 0.22, 0.45), (0.45, 0.42, 0.36), (0.2, 0.35, 0.3))),
        _pick(rng, ((0.85, 0.78, 0.6), (0.9, 0.9, 0.88))),
    )
    rug_col = tx.stripes(rug_s.uv[:, 0], c0, c1, rng.uniform(0.15, 0.3), duty=0.3)
    border = (np.minimum(rug_s.uv[:, 0], 2 * rug.half_x - rug_s.uv[:, 0]) < 0.1) | (
        np.minimum(rug_s.uv[:, 1], 2 * rug.half_y - rug_s.uv[:, 1]) < 0.1
    )
    rug_col[border] = c0 * 0.7
    rug_col = np.clip(rug_col * (1 + 0.08 * tx.smooth_noise(rug_s.uv, rng, scale=0.05)[:, None]), 0, 1)
    pieces.append(Piece("rug", "rug", "furniture", [Part(rug_s, rug_col)]))

    twood = _pick(rng, TABLE_WOODS)
    thick = 0.035
    top_faces = box((2 * table.half_x, 2 * table.half_y, thick), furniture_spacing, rng)
    parts = []
    for name, f in top_faces.items():
        f = f.transformed(np.eye(3), np.array([0, 0, table.top_z - thick]))
        parts.append(
            Part(
                f,
                tx.wood(f.uv, twood, rng, grain=0.02) if name == "+z" else tx.plain(f.uv, twood * 0.85, rng),
            )
        )
    leg_h = table.top_z - thick
    for sx in (-1, 1):
        for sy in (-1, 1):
            for _name, f in box((0.05, 0.05, leg_h), furniture_spacing, rng).items():
                f = f.transformed(
                    np.eye(3), np.array([sx * (table.half_x - 0.07), sy * (table.half_y - 0.07), 0.0])
                )
                parts.append(Part(f, tx.plain(f.uv, twood * 0.8, rng)))
    pieces.append(Piece("table", "table", "furniture", parts))

    # the painting, a little in front of its wall
    _, base, along, inward = walls[painting_wall]
    c_u, c_z, pw, ph = painting
    canvas = rect(base + along * c_u + ez * c_z + inward * 0.01, along, ez, pw, ph, wall_spacing * 0.4, rng)
    cu, cv = canvas.uv[:, 0], canvas.uv[:, 1]
    paint = tx.noisy(
        canvas.uv,
        _pick(rng, ((0.2, 0.4, 0.6), (0.7, 0.5, 0.2), (0.3, 0.5, 0.3))),
        _pick(rng, ((0.9, 0.8, 0.5), (0.8, 0.3, 0.2), (0.2, 0.2, 0.4))),
        rng,
        scale=0.15,
    )
    frame = (np.minimum(cu, pw - cu) < 0.035) | (np.minimum(cv, ph - cv) < 0.035)
    paint[frame] = np.array([0.15, 0.1, 0.06])
    pieces.append(Piece("painting", "painting", "furniture", [Part(canvas, paint)]))
    return pieces, table, rug


# ----------------------------------------------------------------------------------- placement
@dataclass
class Support:
    """A horizontal surface objects stand on: its height and an inside test for xy points."""

    name: str
    z: float
    half_x: float
    half_y: float
    inner: tuple[float, float] | None = None
    """for the floor ring: half extents of the rectangle that is off limits (around the table)"""

    def contains(self, xy: np.ndarray, margin: float) -> bool:
        """Whether every point (P, 2) lies inside the allowed region, at least ``margin`` from its edges."""
        ax, ay = np.abs(xy[:, 0]), np.abs(xy[:, 1])
        ok = bool(np.all((ax <= self.half_x - margin) & (ay <= self.half_y - margin)))
        if ok and self.inner is not None:
            ok = not np.any((ax < self.inner[0] + margin) & (ay < self.inner[1] + margin))
        return ok

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform([-self.half_x, -self.half_y], [self.half_x, self.half_y])


def footprint(parts: list[Part], cell: float) -> np.ndarray:
    """(P, 2) xy of the object's samples thinned to about one per ``cell`` metres (its 2D shadow)."""
    xy = np.concatenate([pt.surface.points[:, :2] for pt in parts])
    keys = np.floor(xy / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return xy[np.sort(first)]


@dataclass
class Placement:
    support: str
    xy: np.ndarray  # (2,) translation
    yaw: float  # radians about +z
    z: float


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def place_objects(
    footprints: list[np.ndarray],
    supports: list[Support],
    on: list[int],
    rng: np.random.Generator,
    *,
    min_gap: float,
    edge_margin: float,
    cluster_probability: float,
    cluster_gap: float,
    attempts: int = 400,
) -> list[Placement]:
    """Collision-free placements of objects with local footprints (P_i, 2) on ``supports[on[i]]``.

    Objects are placed largest first. With probability ``cluster_probability`` an object is put right
    next to one already on its support (footprints at most ``cluster_gap`` apart), which makes objects
    hide one another from some viewpoints; otherwise anywhere on the support. Footprints of different
    objects stay at least ``min_gap`` apart and ``edge_margin`` inside the support.
    """
    order = sorted(range(len(footprints)), key=lambda i: -np.ptp(footprints[i], axis=0).prod())
    placed: dict[int, Placement] = {}
    world: dict[int, np.ndarray] = {}
    for i in order:
        sup = supports[on[i]]
        neighbours = [j for j in placed if on[j] == on[i]]
        tree = cKDTree(np.concatenate([world[j] for j in neighbours])) if neighbours else None
        want_cluster = bool(neighbours) and rng.random() < cluster_probability
        result = None
        for attempt in range(attempts):
            yaw = rng.uniform(0, 2 * math.pi)
            local = footprints[i] @ rot_z(yaw)[:2, :2].T
            if want_cluster and attempt < attempts // 2:
                anchor = world[neighbours[int(rng.integers(len(neighbours)))]]
                a = rng.uniform(0, 2 * math.pi)
                direction = np.array([math.cos(a), math.sin(a)])
                center = anchor.mean(0)
                # slide outwards from the anchor's centre until the footprint is clear of everything
                for step in np.arange(0.0, 0.6, 0.004):
                    xy = center + direction * step
                    d = (
                        tree.query(local + xy, distance_upper_bound=min_gap)[0]
                        if tree is not None
                        else np.inf
                    )
                    if np.all(np.isinf(d)):
                        break
                else:
                    continue
                gap = tree.query(local + xy)[0].min()
                if gap > cluster_gap or not sup.contains(local + xy, edge_margin):
                    continue
            else:
                xy = sup.sample(rng)
                if not sup.contains(local + xy, edge_margin):
                    continue
                if tree is not None and not np.all(
                    np.isinf(tree.query(local + xy, distance_upper_bound=min_gap)[0])
                ):
                    continue
            result = Placement(sup.name, xy, yaw, sup.z)
            break
        if result is None:
            raise ConfigError(
                f"could not place object {i} on the {sup.name} without collisions after {attempts} tries; "
                "use fewer objects (--objects)"
            )
        placed[i] = result
        world[i] = footprints[i] @ rot_z(result.yaw)[:2, :2].T + result.xy
    return [placed[i] for i in range(len(footprints))]


# ----------------------------------------------------------------------------------- cameras
def intrinsics(width: int, height: int, hfov_deg: float) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of a centred pinhole with horizontal field of view ``hfov_deg``."""
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return f, f, width / 2, height / 2


def _roll(w2c: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r @ w2c


def _clear_of_table(eye: np.ndarray, point: np.ndarray, table: Table) -> bool:
    """Whether the segment from ``eye`` (above the table top) to ``point`` (below it) misses the top."""
    if point[2] >= table.top_z or eye[2] <= table.top_z:
        return True
    t = (eye[2] - table.top_z) / (eye[2] - point[2])
    x, y = eye[:2] + t * (point[:2] - eye[:2])
    return not (abs(x) < table.half_x + 0.02 and abs(y) < table.half_y + 0.02)


def _wander(rng: np.random.Generator, theta: np.ndarray, waves: tuple[int, int]) -> np.ndarray:
    """A smooth share in about [0, 1] along the walk: two sines of ``waves`` periods per round (random
    phases) plus a little noise."""
    w = rng.uniform(0, 2 * math.pi, 2)
    return (
        0.5
        + 0.35 * np.sin(waves[0] * theta + w[0])
        + 0.15 * np.sin(waves[1] * theta + w[1])
        + rng.normal(0, 0.05, len(theta))
    )


def orbit_cameras(
    rng: np.random.Generator,
    count: int,
    *,
    target: np.ndarray,
    table: Table,
    distance: tuple[float, float],
    height: tuple[float, float],
    look_jitter: float,
    target_lift: tuple[float, float],
    roll_deg: float,
    width: int,
    height_px: int,
    hfov_deg: float,
    handheld: bool,
    names: list[str],
    side_targets: list[np.ndarray] = (),
    side_look_probability: float = 0.0,
    min_side_views: int = 0,
) -> Cameras:
    """``count`` cameras around the table looking at about ``target`` (OpenCV, world up +z).

    A camera at angle theta stands ``distance`` beyond the table's edge along the ray from the table
    centre at that angle. ``handheld``: a continuous walk once around the target whose distance and height wander smoothly
    through their ranges (the training capture); otherwise independent positions spread evenly in angle
    and drawn uniformly in distance and height (held-out views on the same band).

    ``side_targets`` (points off the table, e.g. objects on the floor): a camera that sees one past the
    table top (the straight line to it does not cross the top) looks at it instead, with probability
    ``side_look_probability``, and at least ``min(min_side_views, max(1, count // 8))`` cameras (the
    closest) look at each.
    """
    phase0 = rng.uniform(0, 2 * math.pi)
    k = np.arange(count)
    if handheld:
        theta = phase0 + 2 * math.pi * (k + rng.uniform(-0.3, 0.3, count)) / count
        u_r = _wander(rng, theta, (2, 5))
        u_h = _wander(rng, theta, (3, 7))
    else:
        theta = phase0 + 2 * math.pi * (k + rng.uniform(0.25, 0.75, count)) / count
        u_r, u_h = rng.uniform(0, 1, count), rng.uniform(0, 1, count)
    d = distance[0] + np.clip(u_r, 0, 1) * (distance[1] - distance[0])
    c, s = np.cos(theta), np.sin(theta)
    edge = np.minimum(table.half_x / np.maximum(np.abs(c), 1e-9), table.half_y / np.maximum(np.abs(s), 1e-9))
    r = edge + d
    z = height[0] + np.clip(u_h, 0, 1) * (height[1] - height[0])
    eyes = np.stack([r * c, r * s, z], 1)
    aims = np.tile(target, (count, 1))
    taken = np.zeros(count, bool)
    for p in side_targets:
        clear = np.array([_clear_of_table(e, p, table) for e in eyes]) & ~taken
        dist = np.linalg.norm(eyes[:, :2] - p[:2], axis=1)
        pick = clear & (rng.random(count) < side_look_probability)
        need = min(min_side_views, max(1, count // 8))
        for i in np.argsort(dist, kind="stable"):
            if pick.sum() >= need:
                break
            pick[i] |= clear[i]
        lerp = rng.uniform(0.6, 0.85, count)[:, None]  # aim between the table and the floor object
        aims[pick] = (target + lerp * (p - target))[pick]
        taken |= pick
    w2c = []
    for i in range(count):
        eye, aim = eyes[i], aims[i]
        look = aim + np.array([*rng.uniform(-look_jitter, look_jitter, 2), rng.uniform(*target_lift)])
        w2c.append(_roll(look_at(eye, look), math.radians(rng.uniform(-roll_deg, roll_deg))))
    fx, fy, cx, cy = intrinsics(width, height_px, hfov_deg)
    return Cameras(
        world_to_cam=np.stack(w2c),
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        width=width,
        height=height_px,
        distortion=[{"model": "PINHOLE"} for _ in range(count)],
        names=names,
    )


def support_surfaces(table: Table, rug: Rug, *, floor_band: float) -> list[Support]:
    """[table top, the floor (on the rug) in a band ``floor_band`` wide around the table]."""
    return [
        Support("table", table.top_z, table.half_x, table.half_y),
        Support(
            "floor",
            rug.z,
            min(rug.half_x, table.half_x + floor_band),
            min(rug.half_y, table.half_y + floor_band),
            inner=(table.half_x + 0.05, table.half_y + 0.05),
        ),
    ]


def contact_shadow(
    points: np.ndarray, occluders: list[np.ndarray], *, radius: float, strength: float
) -> np.ndarray:
    """(M,) brightness factors in (0, 1] darkening support samples near object footprints (P, 2)."""
    if not occluders:
        return np.ones(len(points))
    d = cKDTree(np.concatenate(occluders)).query(points[:, :2])[0]
    return 1 - strength * np.exp(-((d / radius) ** 2))


def under_table_shadow(
    points: np.ndarray, table: Table, *, strength: float, softness: float = 0.25
) -> np.ndarray:
    """(M,) factors darkening floor samples under the table top (a soft-edged rectangle)."""
    dx = np.abs(points[:, 0]) - table.half_x
    dy = np.abs(points[:, 1]) - table.half_y
    outside = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0))
    inside = np.minimum(np.maximum(dx, dy), 0)
    t = np.clip(0.5 - (outside + inside) / softness, 0, 1)
    return 1 - strength * t
