"""False colour for id maps, feature maps and depth maps (uint8 RGB, numpy), reused by the CLI and
by anyone who writes pictures."""

from __future__ import annotations

import numpy as np
import torch

PERCENTILE_LOW = 1.0
"""Lower percentile mapped to 0 when normalising feature/depth channels (robust to outliers)."""
PERCENTILE_HIGH = 99.0
"""Upper percentile mapped to 255."""
GOLDEN = 0.618033988749895
"""Hue step between consecutive ids (golden ratio conjugate: neighbours get distinct hues)."""


def _np(x: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def id_palette(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours for ids 0..n-1 (deterministic; hues spaced by the golden ratio)."""
    i = np.arange(n, dtype=np.float64)
    h = (i * GOLDEN) % 1.0
    s = 0.55 + 0.45 * ((i * 0.37) % 1.0)
    v = 0.75 + 0.25 * ((i * 0.71) % 1.0)
    return (_hsv_to_rgb(h, s, v) * 255.0 + 0.5).astype(np.uint8)


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None] * 6.0) % 6.0
    return v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def colorize_ids(id_map: np.ndarray | torch.Tensor, *, background: int = -1) -> np.ndarray:
    """Integer id map (H, W) -> (H, W, 3) uint8; pixels equal to ``background`` (or negative) are black.

    The same id always gets the same colour, whatever else is in the map.
    """
    ids = _np(id_map)
    if ids.ndim == 3 and ids.shape[-1] == 1:
        ids = ids[..., 0]
    assert ids.ndim == 2, ids.shape
    ids = ids.astype(np.int64)
    bgmask = (ids == background) | (ids < 0)
    top = int(ids.max()) + 1 if ids.size and not bgmask.all() else 1
    pal = id_palette(max(top, 1))
    out = pal[np.clip(ids, 0, top - 1)]
    out[bgmask] = 0
    return out


def _normalise(x: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """Per channel: robust percentiles over ``mask`` pixels -> [0, 1]."""
    ref = x[mask] if mask is not None and mask.any() else x.reshape(-1, x.shape[-1])
    lo = np.percentile(ref, PERCENTILE_LOW, axis=0)
    hi = np.percentile(ref, PERCENTILE_HIGH, axis=0)
    return np.clip((x - lo) / np.maximum(hi - lo, 1e-12), 0.0, 1.0)


def colorize_features(
    feat: np.ndarray | torch.Tensor, *, mask: np.ndarray | torch.Tensor | None = None
) -> np.ndarray:
    """Feature map (H, W, D) -> (H, W, 3) uint8.

    D == 1: grey ramp; D == 2: (f0, f1, 0); D == 3: the channels; D > 3: projection on the first three
    principal components (computed over ``mask`` pixels, e.g. ``alpha > 0.5``). Channels are stretched
    between robust percentiles; pixels outside ``mask`` are black.
    """
    f = _np(feat).astype(np.float64)
    if f.ndim == 2:
        f = f[..., None]
    assert f.ndim == 3, f.shape
    m = None if mask is None else _np(mask).astype(bool).reshape(f.shape[:2])
    h, w, d = f.shape
    if d > 3:
        ref = f[m] if m is not None and m.any() else f.reshape(-1, d)
        mean = ref.mean(0)
        _, _, vt = np.linalg.svd(ref - mean, full_matrices=False)
        basis = vt[:3]
        # deterministic sign: the largest-magnitude loading of each component is positive
        sign = np.sign(basis[np.arange(basis.shape[0]), np.abs(basis).argmax(1)])
        basis = basis * np.where(sign == 0, 1.0, sign)[:, None]
        f = (f - mean) @ basis.T
        if f.shape[-1] < 3:
            f = np.concatenate([f, np.zeros((h, w, 3 - f.shape[-1]))], -1)
    rgb = _normalise(f, m)
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    elif rgb.shape[-1] == 2:
        rgb = np.concatenate([rgb, np.zeros((h, w, 1))], -1)
    out = (rgb * 255.0 + 0.5).astype(np.uint8)
    if m is not None:
        out[~m] = 0
    return out


def colorize_depth(
    depth: np.ndarray | torch.Tensor, *, mask: np.ndarray | torch.Tensor | None = None
) -> np.ndarray:
    """Depth map (H, W) or (H, W, 1) -> (H, W, 3) uint8: near bright, far dark (robust percentiles)."""
    dep = _np(depth).astype(np.float64)
    if dep.ndim == 3:
        dep = dep[..., 0]
    m = None if mask is None else _np(mask).astype(bool).reshape(dep.shape)
    v = 1.0 - _normalise(dep[..., None], m)[..., 0]
    out = np.repeat((v * 255.0 + 0.5).astype(np.uint8)[..., None], 3, axis=-1)
    if m is not None:
        out[~m] = 0
    return out
