"""A tiny hand-made scene for the viewer tests: three coloured blobs (segments 1, 2, 3) along x."""

from __future__ import annotations

import numpy as np
import torch

from realm.scene import GaussianScene

CENTRES = ((-0.8, 0.0, 0.0), (0.0, 0.0, 0.0), (0.8, 0.0, 0.0))
"""The blobs' centres (segments 1, 2, 3)."""


def three_blobs(
    n_per: int = 60, seed: int = 0, *, scale: float = 0.06, opacity_logit: float = 4.0
) -> GaussianScene:
    """``n_per`` Gaussians of std 0.12 around each of :data:`CENTRES`, random colours, in a row along x
    (a camera at y = -3 looking at the origin sees all three)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([torch.tensor(c) + 0.12 * torch.randn(n_per, 3, generator=g) for c in CENTRES])
    n = len(means)
    sh = torch.zeros(n, 4, 3)
    sh[:, 0] = torch.randn(n, 3, generator=g)
    return GaussianScene(
        means=means,
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.full((n, 3), float(np.log(scale))),
        opacity_logits=torch.full((n,), opacity_logit),
        sh=sh,
        attributes={"instance_id": torch.arange(1, 4).repeat_interleave(n_per).int()},
    )
