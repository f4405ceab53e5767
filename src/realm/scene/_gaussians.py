"""The Gaussian scene: a plain container of per-Gaussian tensors."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

SH_C0 = 0.28209479177387814


def sh_degree_from_k(k: int) -> int:
    """Number of SH coefficients per channel K = (d+1)^2 -> degree d (0..3)."""
    d = int(round(math.sqrt(k))) - 1
    if (d + 1) ** 2 != k or not 0 <= d <= 3:
        raise ValueError(f"{k} SH coefficients per channel is not (d+1)^2 for a degree d in 0..3")
    return d


@dataclass
class GaussianScene:
    """N 3D Gaussians.

    Attributes:
        means: (N, 3) float32 world positions.
        quats: (N, 4) float32 rotations as (w, x, y, z), not necessarily normalised.
        log_scales: (N, 3) float32 natural-log standard deviations along the local axes.
        opacity_logits: (N,) float32; opacity = sigmoid(logit).
        sh: (N, K, 3) float32 SH coefficients, K = (degree+1)^2, ``sh[:, 0]`` is DC.
        attributes: optional named per-Gaussian tensors (leading dimension N), e.g. ``"normals"``,
            ``"instance_id"`` (ground truth in synthetic scenes), identity features.
        meta: free-form provenance (source format, source path, PLY header order, ...). Not per-Gaussian.
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    sh: Tensor
    attributes: dict[str, Tensor] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    activated_cache: tuple[Any, ...] | None = field(default=None, init=False, repr=False, compare=False)
    """Renderer cache: (key, scales, opacities) of the current log-scales and opacity logits (see
    ``realm.render._gsplat_backend.activated``); never saved."""

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        assert self.means.shape == (n, 3), self.means.shape
        assert self.quats.shape == (n, 4), self.quats.shape
        assert self.log_scales.shape == (n, 3), self.log_scales.shape
        assert self.opacity_logits.shape == (n,), self.opacity_logits.shape
        assert self.sh.ndim == 3 and self.sh.shape[0] == n and self.sh.shape[2] == 3, self.sh.shape
        sh_degree_from_k(self.sh.shape[1])
        for name, value in self.attributes.items():
            assert value.shape[0] == n, (name, value.shape)

    # ----------------------------------------------------------------- properties
    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    def __len__(self) -> int:
        return self.num_gaussians

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_k(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def scales(self) -> Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def base_colors(self) -> Tensor:
        """(N, 3) view-independent colour from the DC term (not clamped)."""
        return 0.5 + SH_C0 * self.sh[:, 0]

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Axis-aligned (min, max) of the means."""
        if self.num_gaussians == 0:
            z = torch.zeros(3)
            return z, z
        return self.means.min(0).values, self.means.max(0).values

    # ----------------------------------------------------------------- functional updates
    def replace(self, **changes: Any) -> GaussianScene:
        """A copy with some fields replaced (tensors are shared, not copied)."""
        return dataclasses.replace(self, **changes)

    def detached(self) -> GaussianScene:
        """A copy whose geometry and SH tensors are detached from autograd (same storage)."""
        return self.replace(
            means=self.means.detach(),
            quats=self.quats.detach(),
            log_scales=self.log_scales.detach(),
            opacity_logits=self.opacity_logits.detach(),
            sh=self.sh.detach(),
        )

    def to(self, device: torch.device | str) -> GaussianScene:
        return GaussianScene(
            means=self.means.to(device),
            quats=self.quats.to(device),
            log_scales=self.log_scales.to(device),
            opacity_logits=self.opacity_logits.to(device),
            sh=self.sh.to(device),
            attributes={k: v.to(device) for k, v in self.attributes.items()},
            meta=dict(self.meta),
        )

    def subset(self, index: Tensor) -> GaussianScene:
        """Gaussians selected by a boolean mask (N,) or an integer index, attributes included."""
        return GaussianScene(
            means=self.means[index],
            quats=self.quats[index],
            log_scales=self.log_scales[index],
            opacity_logits=self.opacity_logits[index],
            sh=self.sh[index],
            attributes={k: v[index] for k, v in self.attributes.items()},
            meta=dict(self.meta),
        )

    @staticmethod
    def concat(scenes: list[GaussianScene]) -> GaussianScene:
        """Concatenate scenes; SH is padded with zeros to the highest degree; only attributes that
        every scene has are kept."""
        if not scenes:
            raise ValueError("concat needs at least one scene")
        k = max(s.sh.shape[1] for s in scenes)
        shs = [torch.nn.functional.pad(s.sh, (0, 0, 0, k - s.sh.shape[1])) for s in scenes]
        common = set(scenes[0].attributes)
        for s in scenes[1:]:
            common &= set(s.attributes)
        return GaussianScene(
            means=torch.cat([s.means for s in scenes]),
            quats=torch.cat([s.quats for s in scenes]),
            log_scales=torch.cat([s.log_scales for s in scenes]),
            opacity_logits=torch.cat([s.opacity_logits for s in scenes]),
            sh=torch.cat(shs),
            attributes={a: torch.cat([s.attributes[a] for s in scenes]) for a in sorted(common)},
            meta=dict(scenes[0].meta),
        )

    @staticmethod
    def empty(sh_degree: int = 0) -> GaussianScene:
        k = (sh_degree + 1) ** 2
        return GaussianScene(
            means=torch.zeros(0, 3),
            quats=torch.zeros(0, 4),
            log_scales=torch.zeros(0, 3),
            opacity_logits=torch.zeros(0),
            sh=torch.zeros(0, k, 3),
        )
