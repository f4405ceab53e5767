"""Derived maps built on :func:`realm.render.render`: per-pixel id maps from per-Gaussian ids."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from realm.render._api import render
from realm.scene import Cameras, GaussianScene

ID_CHANNELS_PER_PASS = 64
"""One-hot id channels rendered per pass (bounds memory for scenes with many ids)."""


@torch.no_grad()
def render_id_map(
    scene: GaussianScene,
    cameras: Cameras,
    ids: Tensor,
    *,
    min_alpha: float = 0.5,
    background: int = -1,
    **render_kwargs: Any,
) -> Tensor:
    """(C, H, W) int64 map of the id with the largest blended weight at each pixel.

    Args:
        ids: (N,) integer id per Gaussian; negative ids never win.
        min_alpha: pixels whose accumulated opacity is below this get ``background``.
        render_kwargs: passed to :func:`render` (e.g. ``backend``, ``near``).

    Each distinct id is rendered as a one-hot feature channel (in passes of
    ``ID_CHANNELS_PER_PASS``), so a pixel's winner is the id whose Gaussians contribute most weight.
    """
    n = scene.num_gaussians
    assert ids.shape == (n,), ids.shape
    ids = ids.to(scene.device).long()
    uniq = torch.unique(ids[ids >= 0])
    best_w = best_id = alpha = None
    for s in range(0, max(int(uniq.numel()), 1), ID_CHANNELS_PER_PASS):
        group = uniq[s : s + ID_CHANNELS_PER_PASS]
        onehot = (ids[:, None] == group[None, :]).to(scene.means.dtype)
        if group.numel() == 0:
            onehot = torch.zeros(n, 1, dtype=scene.means.dtype, device=scene.device)
        out = render(scene, cameras, features=onehot, rgb=False, depth="none", **render_kwargs)
        w, k = out.features.max(dim=-1)  # (C, H, W)
        gid = group[k] if group.numel() else torch.full_like(k, background)
        if best_w is None:
            best_w, best_id, alpha = w, gid, out.alpha[..., 0]
        else:
            better = w > best_w
            best_w = torch.where(better, w, best_w)
            best_id = torch.where(better, gid, best_id)
    assert best_id is not None and alpha is not None and best_w is not None
    return torch.where((alpha >= min_alpha) & (best_w > 0), best_id, torch.full_like(best_id, background))
