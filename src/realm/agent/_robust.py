"""3D masks robust to what training leaves behind: the spatial core of a per-Gaussian mask.

A trained 3DGS has floaters in free space and stray Gaussians that the identity field labels like the
object in front of or behind them. They are few, but far: one of them moves a mask's bounding box (the
close-ups placed from it), and a removal's hull spans them. :func:`spatial_core` keeps the Gaussians of a
mask that are connected to its body at the mask's own spacing, whatever the scene's density.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CoreConfig:
    """Which Gaussians of a 3D mask make up its spatial core."""

    k: int = 8
    """Each Gaussian is linked to its k nearest Gaussians of the mask..."""
    radius: float = 2.5
    """...that lie within this multiple of the local spacing of the denser of the two (each Gaussian's
    distance to its k-th neighbour in the mask): an isolated floater links to nothing."""
    min_share: float = 0.05
    """Connected pieces with at least this share of the largest piece's Gaussians are kept (an object in
    several pieces keeps them)..."""
    max_gap: float = 6.0
    """...and so are smaller ones within this multiple of the mask's median spacing of a kept piece (an
    eye on a teddy bear's head); lone floaters and small clumps farther out go."""
    min_gaussians: int = 16
    """Masks with fewer Gaussians are returned unchanged (too few to tell a body from strays)."""


def spatial_core(means: np.ndarray, mask: np.ndarray, cfg: CoreConfig = CoreConfig()) -> np.ndarray:
    """(N,) bool: the Gaussians of ``mask`` (N,) bool connected to its body (``means`` (N, 3))."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    mask = np.asarray(mask, bool)
    assert means.shape == (len(mask), 3), (means.shape, mask.shape)
    idx = np.flatnonzero(mask)
    if len(idx) < max(cfg.min_gaussians, 2):
        return mask.copy()
    pts = np.asarray(means[idx], np.float64)
    k = min(cfg.k, len(idx) - 1)
    d, nb = cKDTree(pts).query(pts, k=k + 1)
    spacing = d[:, k]
    i = np.repeat(np.arange(len(idx)), k)
    j = nb[:, 1:].reshape(-1)
    keep = d[:, 1:].reshape(-1) <= cfg.radius * np.minimum(spacing[i], spacing[j])
    graph = coo_matrix((np.ones(int(keep.sum()), np.int8), (i[keep], j[keep])), shape=(len(idx), len(idx)))
    _, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp)
    big = sizes[comp] >= cfg.min_share * sizes.max()
    small = np.flatnonzero(~big)
    if len(small):
        gap, _ = cKDTree(pts[big]).query(pts[small])
        near = np.zeros(len(sizes), bool)  # a small piece is kept whole when any of it is near
        near[comp[small[gap <= cfg.max_gap * float(np.median(spacing))]]] = True
        big |= near[comp]
    out = np.zeros_like(mask)
    out[idx[big]] = True
    return out
