"""Procedural colours for surface samples: named palette, patterns on ``uv`` and baked shading.

Patterns are pure functions of the samples' texture coordinates (metres) and draw their random
parameters (phases, frequencies) from the caller's generator, so a scene is reproducible from its seed.
All colours are linear RGB in [0, 1].
"""

from __future__ import annotations

import math

import numpy as np

# Names used in object names and prompts ("red_mug", "the red mug") -> RGB.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.10, 0.09),
    "blue": (0.10, 0.27, 0.72),
    "green": (0.16, 0.55, 0.22),
    "yellow": (0.95, 0.78, 0.12),
    "orange": (0.93, 0.45, 0.08),
    "purple": (0.45, 0.20, 0.62),
    "pink": (0.93, 0.52, 0.68),
    "white": (0.90, 0.90, 0.87),
    "black": (0.07, 0.07, 0.08),
    "teal": (0.07, 0.55, 0.56),
    "brown": (0.45, 0.27, 0.13),
    "grey": (0.50, 0.51, 0.53),
}


def rgb(name: str) -> np.ndarray:
    return np.array(PALETTE[name], np.float64)


def smooth_noise(x: np.ndarray, rng: np.random.Generator, *, scale: float, octaves: int = 3) -> np.ndarray:
    """(M,) band-limited noise in about [-1, 1] at positions ``x`` (M, d) metres; ``scale`` is the
    largest feature size in metres. A sum of random plane waves, halving in size each octave."""
    m, d = x.shape
    out = np.zeros(m)
    total = 0.0
    for o in range(octaves):
        for _ in range(3):
            direction = rng.normal(size=d)
            direction /= np.linalg.norm(direction) + 1e-12
            freq = 2 * math.pi / scale * (2**o) * rng.uniform(0.7, 1.4)
            amp = 0.5**o
            out += amp * np.sin(x @ direction * freq + rng.uniform(0, 2 * math.pi))
            total += amp
    return out / (total / 1.7)


def mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, 3) blend of colours (3,) or (M, 3) with weights ``t`` (M,) in [0, 1] (0 -> c0)."""
    t = np.clip(t, 0, 1)[:, None]
    return np.asarray(c0) * (1 - t) + np.asarray(c1) * t


def plain(
    uv: np.ndarray,
    base: np.ndarray,
    rng: np.random.Generator,
    *,
    variation: float = 0.04,
    scale: float = 0.08,
) -> np.ndarray:
    """Almost uniform ``base`` with a slight brightness variation of feature size ``scale`` metres."""
    n = smooth_noise(uv, rng, scale=scale)
    return np.clip(base[None] * (1 + variation * n[:, None]), 0, 1)


def stripes(
    coord: np.ndarray, c0: np.ndarray, c1: np.ndarray, period: float, *, duty: float = 0.5, soft: float = 0.08
) -> np.ndarray:
    """Bands of ``c1`` (fraction ``duty`` of each ``period`` metres) on ``c0`` along ``coord`` (M,)."""
    phase = np.mod(coord / period, 1.0)
    edge = soft * 0.5
    t = np.clip((duty + edge - phase) / max(soft, 1e-6), 0, 1) * np.clip(
        (phase + edge) / max(soft, 1e-6), 0, 1
    )
    return mix(c0, c1, t)


def checker(uv: np.ndarray, c0: np.ndarray, c1: np.ndarray, period: float) -> np.ndarray:
    """Squares of side ``period`` metres alternating ``c0``/``c1``."""
    parity = (np.floor(uv[:, 0] / period) + np.floor(uv[:, 1] / period)) % 2
    return mix(c0, c1, parity)


def noisy(
    uv: np.ndarray, c0: np.ndarray, c1: np.ndarray, rng: np.random.Generator, *, scale: float
) -> np.ndarray:
    """Blotches blending ``c0`` and ``c1`` with feature size ``scale`` metres (marble, foliage)."""
    return mix(c0, c1, 0.5 + 0.5 * smooth_noise(uv, rng, scale=scale))


def wood(uv: np.ndarray, base: np.ndarray, rng: np.random.Generator, *, grain: float = 0.012) -> np.ndarray:
    """Wood grain running along ``u``: warped stripes of a darker tone of ``base``."""
    warp = smooth_noise(uv * np.array([0.15, 1.0]), rng, scale=0.25)
    g = 0.5 + 0.5 * np.sin(2 * math.pi * (uv[:, 1] + 0.02 * warp) / grain)
    fine = smooth_noise(uv * np.array([0.05, 1.0]), rng, scale=0.02, octaves=2)
    return np.clip(base[None] * (0.86 + 0.1 * g[:, None] + 0.04 * fine[:, None]), 0, 1)


def planks(
    uv: np.ndarray, base: np.ndarray, rng: np.random.Generator, *, width: float, length: float
) -> np.ndarray:
    """Floor boards: rows ``width`` metres wide along ``u``, staggered joints every ``length`` metres,
    each board tinted a little differently, with grain and dark seams."""
    row = np.floor(uv[:, 1] / width)
    offset = np.mod(row * 0.37, 1.0) * length
    board = np.floor((uv[:, 0] + offset) / length)
    key = (row * 7919 + board * 104729).astype(np.int64)
    uniq, inv = np.unique(key, return_inverse=True)
    tint = rng.uniform(0.82, 1.12, size=len(uniq))[inv]
    col = wood(np.stack([uv[:, 0], uv[:, 1]], 1), base, rng, grain=width / 5) * tint[:, None]
    fv = np.mod(uv[:, 1] / width, 1.0)
    fu = np.mod((uv[:, 0] + offset) / length, 1.0)
    seam = (np.minimum(fv, 1 - fv) < 0.04) | (np.minimum(fu, 1 - fu) < 0.006)
    col[seam] *= 0.55
    return np.clip(col, 0, 1)


def dots(uv: np.ndarray, c0: np.ndarray, c1: np.ndarray, centers: np.ndarray, radius: float) -> np.ndarray:
    """Discs of ``c1`` of ``radius`` metres at ``centers`` (D, 2) in uv on ``c0`` (dice pips, buttons)."""
    if len(centers) == 0:
        return np.tile(c0, (len(uv), 1))
    d = np.linalg.norm(uv[:, None, :] - centers[None], axis=2).min(1)
    return mix(c0, c1, np.clip((radius - d) / (0.25 * radius) + 0.5, 0, 1))


def shade(
    normals: np.ndarray,
    colors: np.ndarray,
    *,
    light_dirs: np.ndarray,
    light_strengths: np.ndarray,
    ambient: float,
) -> np.ndarray:
    """Bake Lambertian lighting: ``colour x (ambient + sum_l s_l max(0, n . l))`` (clipped to 1).
    ``light_dirs`` (L, 3) point from the surface towards the lights."""
    dirs = light_dirs / np.linalg.norm(light_dirs, axis=1, keepdims=True)
    lam = np.clip(normals @ dirs.T, 0, None) @ light_strengths
    return np.clip(colors * (ambient + lam)[:, None], 0, 1)
