"""The object catalogue: how each category is shaped and coloured.

A category has a parameter sampler (sizes, secondary colours, pattern) and a builder that turns the
parameters into coloured surface samples at a given spacing. Drawing parameters and sampling the
surface are separate so that the same object can be sampled twice (once coarsely to measure its area,
once at the spacing that meets its Gaussian budget) with identical shape and colours.

Objects are built in a local frame: +z up, base on z = 0, centred on the z axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from realm.sim import _textures as tx
from realm.sim._shapes import Surface, arc, box, ellipsoid, lathe, line, polyline, rect, torus_arc


@dataclass
class Part:
    """Coloured samples of one piece of an object (``gloss`` scales its view-dependent highlight)."""

    surface: Surface
    colors: np.ndarray  # (M, 3) in [0, 1]
    gloss: float = 0.0
    shaded: bool = True  # False for light sources (no baked shading)


@dataclass
class ObjectSpec:
    """An object before sampling: category, colour name and drawn parameters."""

    category: str
    color: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Category:
    """One kind of object."""

    noun: str
    """how prompts name it ("mug", "soda can")"""
    colors: tuple[str, ...]
    """palette names its main colour is drawn from"""
    draw: Callable[[np.random.Generator, str], dict[str, Any]]
    """parameter sampler (rng, colour name) -> params"""
    build: Callable[[ObjectSpec, float, np.random.Generator], list[Part]]
    """surface builder (spec, spacing metres, rng) -> parts"""
    lookalike: bool = False
    """whether two of them may appear as look-alike distractors"""
    floor: bool = False
    """whether it may stand on the floor instead of the table"""
    explicit: str = "the {color} {noun}"
    """template of the explicit prompt"""


def _other(rng: np.random.Generator, exclude: str, options: tuple[str, ...] | None = None) -> str:
    names = [c for c in (options or tuple(tx.PALETTE)) if c != exclude]
    return names[int(rng.integers(len(names)))]


def _tint(color: str, rng: np.random.Generator) -> np.ndarray:
    """The palette colour with a slight random tint, so two objects of one colour are not identical."""
    return np.clip(tx.rgb(color) * rng.uniform(0.93, 1.05, 3), 0, 1)


def _pattern(
    surf: Surface, base: np.ndarray, second: np.ndarray, kind: str, period: float, rng: np.random.Generator
) -> np.ndarray:
    uv = surf.uv
    if kind == "stripes":
        return tx.stripes(uv[:, 1], base, second, period, duty=0.35)
    if kind == "vstripes":
        return tx.stripes(uv[:, 0], base, second, period, duty=0.5)
    if kind == "checker":
        return tx.checker(uv, base, second, period)
    if kind == "noise":
        return tx.noisy(uv, base, 0.6 * base + 0.4 * second, rng, scale=period * 2)
    return tx.plain(uv, base, rng)


def _snap(period: float, circumference: float) -> float:
    """A period that divides the circumference (no seam in patterns wrapping around a lathe)."""
    return circumference / max(1, round(circumference / period))


def _pick(rng: np.random.Generator, options: list[str]) -> str:
    return options[int(rng.integers(len(options)))]


# --------------------------------------------------------------------------- mug
def _draw_mug(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.038, 0.046),
        "height": rng.uniform(0.088, 0.105),
        "pattern": _pick(rng, ["plain", "plain", "stripes", "vstripes", "checker"]),
        "second": _other(rng, color, ("white", "black", "yellow", "blue", "red")),
        "inner_white": bool(rng.random() < 0.5),
        "tint": _tint(color, rng),
    }


def _build_mug(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, h, t = p["radius"], p["height"], 0.005
    base, second = p["tint"], tx.rgb(p["second"])
    outer = lathe(polyline(line((r, 0.0), (r, h)), arc((r - t / 2, h), t / 2, 0, math.pi, 6)), spacing, rng)
    inner = lathe(
        polyline(line((r - t, h), (r - t, 0.012)), line((r - t, 0.012), (0.0, 0.012))), spacing, rng
    )
    period = _snap(0.018, 2 * math.pi * r) if p["pattern"] in ("vstripes", "checker") else 0.018
    handle_r = 0.3 * h
    handle = torus_arc(handle_r, 0.0065, -math.pi / 2 - 0.7, math.pi / 2 + 0.7, spacing, rng)
    handle = handle.transformed(np.eye(3), np.array([r + 0.15 * handle_r, 0.0, 0.5 * h]))
    handle = handle.select(np.hypot(handle.points[:, 0], handle.points[:, 1]) > r)
    inner_col = tx.rgb("white") if p["inner_white"] else base
    return [
        Part(outer, _pattern(outer, base, second, p["pattern"], period, rng), gloss=0.8),
        Part(inner, tx.plain(inner.uv, inner_col * 0.92, rng), gloss=0.5),
        Part(handle, tx.plain(handle.uv, base, rng), gloss=0.8),
    ]


# --------------------------------------------------------------------------- soda can
def _draw_can(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.031, 0.034),
        "height": rng.uniform(0.115, 0.125),
        "second": _other(rng, color, ("white", "yellow", "black")),
        "tint": _tint(color, rng),
    }


def _build_can(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, h = p["radius"], p["height"]
    prof = polyline(
        line((0.86 * r, 0.0), (r, 0.012)),
        line((r, 0.012), (r, h - 0.014)),
        line((r, h - 0.014), (0.84 * r, h)),
        line((0.84 * r, h), (0.78 * r, h - 0.002)),
        line((0.78 * r, h - 0.002), (0.0, h - 0.004)),
    )
    surf = lathe(prof, spacing, rng)
    z = surf.points[:, 2]
    metal = np.array([0.72, 0.73, 0.75])
    label = tx.stripes(
        surf.uv[:, 1] + 0.01 * np.sin(surf.uv[:, 0] / r * 2), p["tint"], tx.rgb(p["second"]), 0.05, duty=0.2
    )
    col = np.where(((z > 0.012) & (z < h - 0.014))[:, None], label, tx.plain(surf.uv, metal, rng))
    return [Part(surf, col, gloss=1.0)]


# --------------------------------------------------------------------------- water bottle
def _draw_bottle(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.032, 0.038),
        "body": rng.uniform(0.15, 0.18),
        "neck": rng.uniform(0.013, 0.016),
        "cap": _pick(rng, ["white", "black", "blue", "grey"]),
        "label": _other(rng, color, ("white", "yellow", "blue", "red", "grey")),
        "tint": _tint(color, rng),
    }


def _build_bottle(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, hb, rn = p["radius"], p["body"], p["neck"]
    shoulder = np.stack(
        [
            rn + (r - rn) * np.cos(np.linspace(0, math.pi / 2, 12)),
            hb + 0.045 * np.sin(np.linspace(0, math.pi / 2, 12)),
        ],
        1,
    )
    body = lathe(
        polyline(
            line((0.9 * r, 0.0), (r, 0.006)),
            line((r, 0.006), (r, hb)),
            shoulder,
            line((rn, hb + 0.045), (rn, hb + 0.06)),
        ),
        spacing,
        rng,
    )
    rc, z0 = rn + 0.003, hb + 0.055
    cap = lathe(
        polyline(line((rc, z0), (rc, z0 + 0.022)), line((rc, z0 + 0.022), (0.0, z0 + 0.022))), spacing, rng
    )
    z = body.points[:, 2]
    in_label = (z > 0.35 * hb) & (z < 0.75 * hb)
    col = np.where(
        in_label[:, None], tx.plain(body.uv, tx.rgb(p["label"]), rng), tx.plain(body.uv, p["tint"], rng)
    )
    return [Part(body, col, gloss=1.0), Part(cap, tx.plain(cap.uv, tx.rgb(p["cap"]), rng), gloss=0.4)]


# --------------------------------------------------------------------------- bowl
def _draw_bowl(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.07, 0.088),
        "height": rng.uniform(0.045, 0.06),
        "second": _other(rng, color, ("white", "black", "yellow", "blue")),
        "rim_band": bool(rng.random() < 0.6),
        "tint": _tint(color, rng),
    }


def _bowl_curve(rb: float, r: float, h: float, z0: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, math.pi / 2, n)
    return np.stack([rb + (r - rb) * np.sin(a), z0 + (h - z0) * (1 - np.cos(a))], 1)


def _build_bowl(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, h, t = p["radius"], p["height"], 0.005
    rb = 0.45 * r
    outer = _bowl_curve(rb, r, h, 0.0)
    inner = _bowl_curve(rb - t, r - t, h, t)[::-1]
    prof = polyline(outer, arc((r - t / 2, h), t / 2, 0, math.pi, 6), inner, line((rb - t, t), (0.0, t)))
    surf = lathe(prof, spacing, rng)
    base = p["tint"]
    col = tx.plain(surf.uv, base, rng)
    if p["rim_band"]:
        z = surf.points[:, 2]
        outside = surf.normals[:, 2] < 0.6
        band = (
            (z > h - 0.016)
            & (z < h - 0.008)
            & outside
            & (np.hypot(surf.points[:, 0], surf.points[:, 1]) > r - t * 0.5 - 0.01)
        )
        col[band] = tx.rgb(p["second"])
    return [Part(surf, col, gloss=0.7)]


# --------------------------------------------------------------------------- ball
def _draw_ball(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.032, 0.045),
        "pattern": _pick(rng, ["plain", "vstripes", "seam"]),
        "second": _other(rng, color, ("white", "yellow", "blue", "red")),
        "tint": _tint(color, rng),
    }


def _build_ball(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r = p["radius"]
    surf = lathe(arc((0.0, r), r, -math.pi / 2, math.pi / 2, 32), spacing, rng)
    base, second = p["tint"], tx.rgb(p["second"])
    if p["pattern"] == "vstripes":
        col = tx.stripes(surf.uv[:, 0], base, second, 2 * math.pi * r / 6)
    elif p["pattern"] == "seam":  # tennis-ball style curve
        theta = surf.uv[:, 0] / r
        zc = (surf.points[:, 2] - r) / r
        seam = np.abs(zc - 0.55 * np.sin(2 * theta)) < 0.08
        col = tx.plain(surf.uv, base, rng)
        col[seam] = second
    else:
        col = tx.plain(surf.uv, base, rng)
    return [Part(surf, col, gloss=0.5)]


# --------------------------------------------------------------------------- book
def _draw_book(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "size": (rng.uniform(0.15, 0.23), rng.uniform(0.11, 0.16), rng.uniform(0.02, 0.04)),
        "second": _other(rng, color, ("white", "yellow", "black", "red")),
        "tint": _tint(color, rng),
    }


def _build_book(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    sx, sy, sz = p["size"]
    faces = box((sx, sy, sz), spacing, rng)
    base, second = p["tint"], tx.rgb(p["second"])
    paper = np.array([0.93, 0.91, 0.84])
    parts = []
    for name, f in faces.items():
        if name == "+z":
            col = tx.stripes(f.uv[:, 1], base, second, sy, duty=0.12)
            col = np.where((f.uv[:, 0] < 0.012)[:, None], base * 0.7, col)
        elif name == "-x":  # spine
            col = tx.stripes(f.uv[:, 0], base * 0.85, second, sy / 3, duty=0.15)
        else:  # page block
            col = tx.stripes(f.uv[:, 1], paper, paper * 0.85, 0.0025, duty=0.3, soft=0.5)
            edge = (f.uv[:, 1] < 0.003) | (f.uv[:, 1] > sz - 0.003)
            col[edge] = base
        parts.append(Part(f, col, gloss=0.2))
    return parts


# --------------------------------------------------------------------------- teddy bear
def _draw_teddy(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {"scale": rng.uniform(0.85, 1.25), "tint": _tint(color, rng)}


def _ellipsoid_inside(
    p: np.ndarray, center: np.ndarray, radii: np.ndarray, margin: float = 0.98
) -> np.ndarray:
    return (((p - center) / radii) ** 2).sum(1) < margin


def _build_teddy(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    s = spec.params["scale"]
    fur = spec.params["tint"]
    light = np.clip(fur * 1.35 + 0.12, 0, 1)
    dark = np.array([0.05, 0.04, 0.04])
    # (centre, radii, colour) in metres before scaling; +x is the bear's front
    blobs = [
        ((0.0, 0.0, 0.058), (0.042, 0.046, 0.058), fur),  # body
        ((0.0, 0.0, 0.142), (0.038, 0.04, 0.036), fur),  # head
        ((-0.004, 0.03, 0.172), (0.012, 0.012, 0.013), fur),  # ears
        ((-0.004, -0.03, 0.172), (0.012, 0.012, 0.013), fur),
        ((0.033, 0.0, 0.134), (0.016, 0.018, 0.014), light),  # snout
        ((0.049, 0.0, 0.138), (0.006, 0.007, 0.005), dark),  # nose
        ((0.03, 0.015, 0.152), (0.005, 0.005, 0.005), dark),  # eyes
        ((0.03, -0.015, 0.152), (0.005, 0.005, 0.005), dark),
        ((0.012, 0.046, 0.07), (0.016, 0.016, 0.032), fur),  # arms
        ((0.012, -0.046, 0.07), (0.016, 0.016, 0.032), fur),
        ((0.03, 0.024, 0.018), (0.03, 0.018, 0.018), fur),  # legs
        ((0.03, -0.024, 0.018), (0.03, 0.018, 0.018), fur),
        ((0.0, 0.0, 0.062), (0.03, 0.036, 0.04), light),  # belly patch, pushed to the front below
    ]
    centers = [np.array(c) * s for c, _, _ in blobs]
    radii = [np.array(r) * s for _, r, _ in blobs]
    centers[-1] = centers[-1] + np.array([0.016 * s, 0, 0])
    parts = []
    for i, (c, r, col) in enumerate(zip(centers, radii, [b[2] for b in blobs], strict=True)):
        surf = ellipsoid(c, tuple(r), spacing, rng)
        keep = np.ones(len(surf), bool)
        for j, (c2, r2) in enumerate(zip(centers, radii, strict=True)):
            if j != i and not (i == len(blobs) - 1 and j == 0):
                keep &= ~_ellipsoid_inside(surf.points, c2, r2)
        if i == 0:  # body hides under the belly patch
            keep &= ~_ellipsoid_inside(surf.points, centers[-1], radii[-1])
        surf = surf.select(keep & (surf.points[:, 2] > 0.0))
        parts.append(Part(surf, tx.noisy(surf.uv, col, col * 0.75, rng, scale=0.01), gloss=0.0))
    return parts


# --------------------------------------------------------------------------- desk lamp
def _draw_lamp(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "height": rng.uniform(0.3, 0.38),
        "shade_r": rng.uniform(0.09, 0.11),
        "base_r": rng.uniform(0.06, 0.075),
        "metal": _pick(rng, ["black", "grey", "white"]),
        "tint": _tint(color, rng),
    }


def _build_lamp(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    h, rs, rb = p["height"], p["shade_r"], p["base_r"]
    metal = tx.rgb(p["metal"]) * 0.9 + 0.05
    base = lathe(
        polyline(line((rb, 0.0), (rb * 0.92, 0.022)), line((rb * 0.92, 0.022), (0.0, 0.024))), spacing, rng
    )
    z_shade_bottom, z_shade_top = h - 0.13, h
    pole = lathe(line((0.007, 0.024), (0.007, z_shade_top)), spacing, rng)
    rt = 0.45 * rs
    outer = lathe(
        polyline(
            line((rs, z_shade_bottom), (rt, z_shade_top)), line((rt, z_shade_top), (0.008, z_shade_top))
        ),
        spacing,
        rng,
    )
    inner = lathe(line((rt - 0.002, z_shade_top - 0.002), (rs - 0.002, z_shade_bottom)), spacing, rng)
    bulb = lathe(arc((0.0, z_shade_bottom + 0.035), 0.026, -math.pi / 2, math.pi / 2, 16), spacing, rng)
    return [
        Part(base, tx.plain(base.uv, metal, rng), gloss=0.9),
        Part(pole, tx.plain(pole.uv, metal, rng), gloss=0.9),
        Part(outer, tx.noisy(outer.uv, p["tint"], p["tint"] * 0.85, rng, scale=0.01), gloss=0.1),
        Part(inner, np.tile(np.clip(p["tint"] * 0.5 + 0.55, 0, 1), (len(inner), 1)), gloss=0.0, shaded=False),
        Part(bulb, np.tile([1.0, 0.96, 0.85], (len(bulb), 1)), gloss=0.0, shaded=False),
    ]


# --------------------------------------------------------------------------- potted plant
def _draw_plant(rng: np.random.Generator, color: str) -> dict[str, Any]:
    n = int(rng.integers(8, 13))
    return {
        "pot_r": rng.uniform(0.05, 0.065),
        "pot_h": rng.uniform(0.08, 0.11),
        "leaves": [
            (
                rng.uniform(0, 2 * math.pi),
                rng.uniform(0.35, 1.2),
                rng.uniform(0.05, 0.085),
                rng.uniform(0.018, 0.03),
            )
            for _ in range(n)
        ],
        "leaf_green": rng.uniform(0.8, 1.2),
        "tint": _tint(color, rng),
    }


def _build_plant(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, h = p["pot_r"], p["pot_h"]
    rb = 0.75 * r
    pot = lathe(
        polyline(
            line((rb, 0.0), (r, h)),
            line((r, h), (r + 0.006, h)),
            line((r + 0.006, h), (r + 0.006, h + 0.012)),
            line((r + 0.006, h + 0.012), (r - 0.004, h + 0.012)),
            line((r - 0.004, h + 0.012), (r - 0.004, h - 0.005)),
        ),
        spacing,
        rng,
    )
    soil = rect(np.array([0, 0, h - 0.008]), np.eye(3)[0], np.eye(3)[1], 2 * r, 2 * r, spacing, rng)
    soil = soil.select(np.hypot(soil.points[:, 0], soil.points[:, 1]) < r - 0.004)
    parts = [
        Part(pot, tx.noisy(pot.uv, p["tint"], p["tint"] * 0.8, rng, scale=0.02), gloss=0.3),
        Part(
            soil,
            tx.noisy(soil.uv, np.array([0.25, 0.16, 0.09]), np.array([0.12, 0.08, 0.05]), rng, scale=0.006),
        ),
    ]
    green = np.clip(np.array([0.16, 0.45, 0.14]) * p["leaf_green"], 0, 1)
    for az, tilt, length, width in p["leaves"]:
        d = np.array([math.cos(az) * math.cos(tilt), math.sin(az) * math.cos(tilt), math.sin(tilt)])
        w = np.array([-math.sin(az), math.cos(az), 0.0])
        n = np.cross(d, w)
        rot = np.stack([d, w, n], 1)
        center = np.array([0, 0, h - 0.01]) + d * length * 0.95
        leaf = ellipsoid(center, (length, width, 0.0015), spacing, rng, rotation=rot)
        col = tx.noisy(leaf.uv, green, green * 1.5, rng, scale=0.03)
        parts.append(Part(leaf, col, gloss=0.4))
    return parts


# --------------------------------------------------------------------------- gift box
def _draw_gift(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "size": (rng.uniform(0.1, 0.16), rng.uniform(0.1, 0.16), rng.uniform(0.07, 0.12)),
        "pattern": _pick(rng, ["plain", "checker", "vstripes"]),
        "second": _other(rng, color, ("white", "yellow", "red", "blue")),
        "ribbon": _other(rng, color, ("yellow", "red", "white", "purple")),
        "tint": _tint(color, rng),
    }


def _build_gift(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    sx, sy, sz = p["size"]
    parts = []
    for name, f in box((sx, sy, sz), spacing, rng).items():
        col = _pattern(f, p["tint"], tx.rgb(p["second"]), p["pattern"], 0.025, rng)
        x, y = f.points[:, 0], f.points[:, 1]
        ribbon = ((np.abs(x) < 0.008) & (name not in ("+x", "-x"))) | (
            (np.abs(y) < 0.008) & (name not in ("+y", "-y"))
        )
        col[ribbon] = tx.rgb(p["ribbon"])
        parts.append(Part(f, col, gloss=0.3))
    return parts


# --------------------------------------------------------------------------- party hat
def _draw_hat(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.045, 0.06),
        "height": rng.uniform(0.12, 0.16),
        "second": _other(rng, color, ("white", "yellow", "pink", "blue")),
        "tint": _tint(color, rng),
    }


def _build_hat(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    p = spec.params
    r, h = p["radius"], p["height"]
    cone = lathe(line((r, 0.0), (0.0, h)), spacing, rng)
    inside = lathe(line((0.0, h - 0.004), (r - 0.002, 0.0)), spacing, rng)
    pom = ellipsoid(np.array([0, 0, h]), (0.013, 0.013, 0.013), spacing, rng)
    spiral = cone.uv[:, 1] + 0.4 * cone.uv[:, 0] / (2 * math.pi * r) * 0.05
    col = tx.stripes(spiral, p["tint"], tx.rgb(p["second"]), 0.03, duty=0.4)
    return [
        Part(cone, col, gloss=0.3),
        Part(inside, np.tile(p["tint"] * 0.7, (len(inside), 1))),
        Part(pom, tx.noisy(pom.uv, tx.rgb(p["second"]), tx.rgb(p["second"]) * 0.8, rng, scale=0.004)),
    ]


# --------------------------------------------------------------------------- die
_PIPS = {
    1: [(0, 0)],
    2: [(-1, -1), (1, 1)],
    3: [(-1, -1), (0, 0), (1, 1)],
    4: [(-1, -1), (-1, 1), (1, -1), (1, 1)],
}
_PIPS[5] = _PIPS[4] + [(0, 0)]
_PIPS[6] = _PIPS[4] + [(-1, 0), (1, 0)]
_FACE_VALUE = {"+z": 1, "-z": 6, "+x": 2, "-x": 5, "+y": 3, "-y": 4}


def _draw_die(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {"side": rng.uniform(0.022, 0.03), "tint": _tint(color, rng)}


def _build_die(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    a = spec.params["side"]
    base = spec.params["tint"]
    pip = tx.rgb("black") if base.mean() > 0.35 else tx.rgb("white")
    parts = []
    for name, f in box((a, a, a), spacing, rng).items():
        centers = (np.array(_PIPS[_FACE_VALUE[name]], np.float64) * 0.28 + 0.5) * a
        parts.append(Part(f, tx.dots(f.uv, base, pip, centers, 0.09 * a), gloss=0.6))
    return parts


# --------------------------------------------------------------------------- apple
def _draw_apple(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {"radius": rng.uniform(0.034, 0.042), "tint": _tint(color, rng)}


def _build_apple(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    r = spec.params["radius"]
    a = np.linspace(-math.pi / 2, math.pi / 2, 40)
    pr = r * np.cos(a) * (1 + 0.06 * np.sin(a))
    pz = r * 0.92 * (1 + np.sin(a))
    pz = (
        pz
        - 0.16 * r * np.exp(-((pr / (0.32 * r)) ** 2)) * (a > 0)
        + 0.1 * r * np.exp(-((pr / (0.3 * r)) ** 2)) * (a < 0)
    )
    pz -= pz.min()
    surf = lathe(np.stack([pr, pz], 1), spacing, rng)
    base = spec.params["tint"]
    streak = tx.smooth_noise(np.stack([surf.uv[:, 0] * 3, surf.uv[:, 1] * 0.3], 1), rng, scale=0.02)
    col = tx.mix(base, np.clip(base * 0.7 + np.array([0.15, 0.12, 0.0]), 0, 1), 0.5 + 0.5 * streak)
    top = float(pz[-1])
    stem = lathe(
        polyline(
            line((0.0022, top - 0.004), (0.0016, top + 0.014)),
            line((0.0016, top + 0.014), (0.0, top + 0.014)),
        ),
        spacing,
        rng,
    )
    return [Part(surf, col, gloss=0.7), Part(stem, np.tile([0.3, 0.2, 0.1], (len(stem), 1)))]


# --------------------------------------------------------------------------- candle
def _draw_candle(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {"radius": rng.uniform(0.024, 0.034), "height": rng.uniform(0.07, 0.13), "tint": _tint(color, rng)}


def _build_candle(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    r, h = spec.params["radius"], spec.params["height"]
    body = lathe(polyline(line((r, 0.0), (r, h)), line((r, h), (0.0, h - 0.004))), spacing, rng)
    wick = lathe(
        polyline(line((0.0012, h - 0.004), (0.0012, h + 0.009)), line((0.0012, h + 0.009), (0.0, h + 0.009))),
        spacing,
        rng,
    )
    return [
        Part(body, tx.plain(body.uv, spec.params["tint"], rng, variation=0.03), gloss=0.3),
        Part(wick, np.tile([0.05, 0.04, 0.03], (len(wick), 1))),
    ]


# --------------------------------------------------------------------------- battery
def _draw_battery(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.0125, 0.0135),
        "length": rng.uniform(0.05, 0.06),
        "tint": _tint(color, rng),
    }


def _lying(parts: list[Part], radius: float) -> list[Part]:
    """Turn parts built along +z onto their side (axis along +x), resting on z = 0."""
    rot = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])  # z -> x, x -> -z
    return [
        Part(pt.surface.transformed(rot, np.array([0, 0, radius])), pt.colors, pt.gloss, pt.shaded)
        for pt in parts
    ]


def _build_battery(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    r, length = spec.params["radius"], spec.params["length"]
    z0 = -length / 2
    body = lathe(
        polyline(line((0.0, z0), (r, z0)), line((r, z0), (r, -z0)), line((r, -z0), (0.0, -z0))), spacing, rng
    )
    nub = lathe(
        polyline(
            line((0.0025, -z0), (0.0025, -z0 + 0.0015)), line((0.0025, -z0 + 0.0015), (0.0, -z0 + 0.0015))
        ),
        spacing,
        rng,
    )
    z = body.points[:, 2]
    col = np.where((z > 0.25 * length)[:, None], np.array([0.78, 0.5, 0.2]), spec.params["tint"])
    col = np.where((np.abs(z) > 0.49 * length)[:, None], np.array([0.72, 0.72, 0.74]), col)
    return _lying(
        [Part(body, col, gloss=1.0), Part(nub, np.tile([0.75, 0.75, 0.77], (len(nub), 1)), gloss=1.0)], r
    )


# --------------------------------------------------------------------------- remote control
def _draw_remote(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "size": (rng.uniform(0.15, 0.18), rng.uniform(0.042, 0.05), rng.uniform(0.016, 0.02)),
        "tint": _tint(color, rng),
    }


def _build_remote(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    sx, sy, sz = spec.params["size"]
    base = spec.params["tint"]
    button = np.clip(1.0 - base * 0.8, 0.1, 0.9)
    parts = []
    for name, f in box((sx, sy, sz), spacing, rng).items():
        if name == "+z":
            grid = np.array(
                [(sx * (0.3 + 0.09 * i), sy * (0.25 + 0.25 * j)) for i in range(6) for j in range(3)]
            )
            col = tx.dots(f.uv, base, button, grid, 0.0042)
            col = tx.dots(f.uv, col, tx.rgb("red"), np.array([[sx * 0.12, sy * 0.5]]), 0.005)
        else:
            col = tx.plain(f.uv, base * 0.9, rng)
        parts.append(Part(f, col, gloss=0.5))
    return parts


# --------------------------------------------------------------------------- alarm clock
def _draw_clock(rng: np.random.Generator, color: str) -> dict[str, Any]:
    return {
        "radius": rng.uniform(0.048, 0.06),
        "depth": rng.uniform(0.035, 0.05),
        "tint": _tint(color, rng),
        "hands": rng.uniform(0, 2 * math.pi, 2),
    }


def _build_clock(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    r, d = spec.params["radius"], spec.params["depth"]
    rf = r - 0.006
    shell = lathe(
        polyline(line((0.0, 0.0), (r, 0.0)), line((r, 0.0), (r, d)), line((r, d), (rf, d))), spacing, rng
    )
    face = lathe(line((rf, d - 0.003), (0.0, d - 0.003)), spacing, rng)
    x, y = face.points[:, 0], face.points[:, 1]
    ang, rad = np.arctan2(y, x), np.hypot(x, y)
    col = np.tile([0.95, 0.94, 0.9], (len(face), 1))
    tick = (rad > 0.78 * rf) & (rad < 0.92 * rf) & (np.abs(np.mod(ang * 6 / math.pi + 0.5, 1.0) - 0.5) < 0.12)
    for a, length, width in ((spec.params["hands"][0], 0.5, 0.004), (spec.params["hands"][1], 0.75, 0.0025)):
        along = x * math.cos(a) + y * math.sin(a)
        across = -x * math.sin(a) + y * math.cos(a)
        tick |= (along > -0.004) & (along < length * rf) & (np.abs(across) < width)
    col[tick] = [0.06, 0.06, 0.07]
    parts = [Part(shell, tx.plain(shell.uv, spec.params["tint"], rng), gloss=0.8), Part(face, col, gloss=0.6)]
    rot = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # lathe axis z -> -y (face looks along -y)
    return [Part(pt.surface.transformed(rot, np.array([0, d / 2, r])), pt.colors, pt.gloss) for pt in parts]


_ANY = tuple(tx.PALETTE)
CATEGORIES: dict[str, Category] = {
    "mug": Category(
        "mug",
        ("red", "blue", "green", "yellow", "white", "black", "teal", "pink", "orange"),
        _draw_mug,
        _build_mug,
        lookalike=True,
    ),
    "soda_can": Category(
        "soda can",
        ("red", "blue", "green", "yellow", "orange", "purple", "black", "teal"),
        _draw_can,
        _build_can,
        lookalike=True,
    ),
    "water_bottle": Category(
        "water bottle",
        ("blue", "green", "teal", "pink", "purple", "grey", "orange"),
        _draw_bottle,
        _build_bottle,
        lookalike=True,
    ),
    "bowl": Category(
        "bowl",
        ("white", "blue", "red", "green", "yellow", "teal", "orange"),
        _draw_bowl,
        _build_bowl,
        lookalike=True,
    ),
    "ball": Category(
        "ball",
        ("red", "blue", "yellow", "green", "orange", "purple", "pink"),
        _draw_ball,
        _build_ball,
        lookalike=True,
        floor=True,
    ),
    "book": Category(
        "book",
        ("red", "blue", "green", "purple", "black", "orange", "teal", "brown"),
        _draw_book,
        _build_book,
        lookalike=True,
    ),
    "teddy_bear": Category(
        "teddy bear", ("brown", "white", "pink", "grey", "yellow"), _draw_teddy, _build_teddy, floor=True
    ),
    "desk_lamp": Category(
        "desk lamp", ("white", "red", "blue", "green", "yellow", "black", "orange"), _draw_lamp, _build_lamp
    ),
    "potted_plant": Category(
        "potted plant",
        ("white", "blue", "orange", "grey", "black", "yellow"),
        _draw_plant,
        _build_plant,
        floor=True,
        explicit="the plant in the {color} pot",
    ),
    "gift_box": Category(
        "gift box",
        ("red", "blue", "green", "purple", "pink", "yellow", "teal"),
        _draw_gift,
        _build_gift,
        floor=True,
    ),
    "party_hat": Category(
        "party hat", ("red", "blue", "green", "purple", "pink", "yellow", "orange"), _draw_hat, _build_hat
    ),
    "die": Category("die", ("white", "red", "black", "green", "blue"), _draw_die, _build_die, lookalike=True),
    "apple": Category("apple", ("red", "green", "yellow"), _draw_apple, _build_apple, lookalike=True),
    "candle": Category(
        "candle",
        ("white", "red", "purple", "yellow", "pink", "teal"),
        _draw_candle,
        _build_candle,
        lookalike=True,
    ),
    "battery": Category(
        "battery", ("black", "blue", "red", "green", "yellow"), _draw_battery, _build_battery
    ),
    "remote_control": Category("remote control", ("black", "grey", "white"), _draw_remote, _build_remote),
    "alarm_clock": Category(
        "alarm clock",
        ("red", "blue", "green", "yellow", "black", "white", "orange", "teal"),
        _draw_clock,
        _build_clock,
    ),
}


def draw_spec(category: str, color: str, rng: np.random.Generator) -> ObjectSpec:
    """Parameters of one object of ``category`` with main colour ``color``."""
    return ObjectSpec(category, color, CATEGORIES[category].draw(rng, color))


def build_parts(spec: ObjectSpec, spacing: float, rng: np.random.Generator) -> list[Part]:
    """The object's coloured samples at ``spacing`` metres, in its local frame (base on z = 0)."""
    parts = [pt for pt in CATEGORIES[spec.category].build(spec, spacing, rng) if len(pt.surface)]
    zmin = min(float(pt.surface.points[:, 2].min()) for pt in parts)
    return [
        Part(pt.surface.transformed(np.eye(3), np.array([0, 0, -zmin])), pt.colors, pt.gloss, pt.shaded)
        for pt in parts
    ]
