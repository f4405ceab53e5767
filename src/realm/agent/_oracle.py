"""Ground truth for simulated models: the true instance-id map of any rendered view."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from realm.scene import Cameras, GaussianScene


class GroundTruthSource(Protocol):
    """Anything that renders the ground-truth instance ids of cameras (for simulated models only)."""

    def id_maps(self, cameras: Cameras) -> np.ndarray:
        """(C, H, W) int32 ground-truth id maps (0 = empty)."""
        ...


@dataclass
class GroundTruthOracle:
    """Renders the per-Gaussian ground-truth ids of a synthetic scene from any camera.

    Only simulated models (evaluation tools) read it; real models never see ground truth.
    """

    scene: GaussianScene
    gaussian_ids: torch.Tensor
    """(N,) int64 ground-truth instance id per Gaussian (0 = none)."""
    min_alpha: float = 0.5
    """Pixels with rendered opacity below this are empty (id 0)."""
    backend: str = "auto"

    def __post_init__(self) -> None:
        self.gaussian_ids = torch.as_tensor(self.gaussian_ids, dtype=torch.int64, device=self.scene.device)
        assert self.gaussian_ids.shape == (self.scene.num_gaussians,), self.gaussian_ids.shape
        self._ids = torch.unique(self.gaussian_ids)
        self._ids = self._ids[self._ids > 0]
        lut = torch.full(
            (int(self.gaussian_ids.max()) + 1 if len(self.gaussian_ids) else 1,), -1, dtype=torch.int64
        )
        lut[self._ids.cpu()] = torch.arange(len(self._ids))
        self._col = lut.to(self.scene.device)[self.gaussian_ids]

    @torch.no_grad()
    def id_maps(self, cameras: Cameras) -> np.ndarray:
        """(C, H, W) int32 ground-truth id maps."""
        from realm.render import render

        k = len(self._ids)
        onehot = torch.zeros(self.scene.num_gaussians, max(k, 1), device=self.scene.device)
        valid = self._col >= 0
        onehot[valid, self._col[valid]] = 1.0
        out = render(self.scene, cameras, features=onehot, rgb=False, depth="none", backend=self.backend)
        assert out.features is not None
        best = out.features.argmax(-1)
        ids = self._ids.to(best.device)[best] if k else torch.zeros_like(best)
        ids[out.alpha[..., 0] < self.min_alpha] = 0
        return ids.cpu().numpy().astype(np.int32)
