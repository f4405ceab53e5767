"""Training options (defaults follow gsplat's ``simple_trainer``; docs/TRAINING.md lists the differences)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class TrainConfig:
    """How ``realm train`` fits 3D Gaussians to a capture."""

    steps: int = 30_000
    """Optimisation steps (one training image per step)."""
    eval_steps: tuple[int, ...] = (7_000, 30_000)
    """Steps at which the held-out views are scored and a PLY is saved (the last step always is)."""
    checkpoint_every: int = 1_000
    """Write a resumable checkpoint every this many steps (0: only at the end)."""
    seed: int = 0
    """Seed of every random choice (initialisation, image order, densification samples)."""
    data_factor: int = 1
    """Downscale the images (and intrinsics) by this integer factor before training."""
    test_every: int = 8
    """Hold out every this-th image (sorted by name) for evaluation, unless the capture has ``split.json``."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB in [0, 1] that RGBA images are composited onto and renders are composited over."""
    sh_degree: int = 3
    """Highest spherical-harmonics degree."""
    sh_degree_interval: int = 1_000
    """Raise the active SH degree by one every this many steps."""
    ssim_lambda: float = 0.2
    """Loss = (1 - lambda) L1 + lambda (1 - SSIM)."""
    init: Literal["auto", "sfm", "random"] = "auto"
    """Initial Gaussians: the SfM points ("auto" when there are any) or random inside the frustums' common bounds."""
    init_num_points: int = 100_000
    """Number of random initial Gaussians (random init only)."""
    init_extent: float = 3.0
    """Random init samples a cube of half-side ``init_extent * scene_scale`` around the cameras' centre."""
    init_min_view_fraction: float = 0.5
    """Random init keeps a sample only when at least this share of the cameras sees it."""
    init_opacity: float = 0.1
    """Initial opacity of every Gaussian."""
    init_scale: float = 1.0
    """Initial scale = this times the mean distance to the 3 nearest initial points."""
    means_lr: float = 1.6e-4
    """Adam learning rate of the means, times the scene scale."""
    means_lr_final: float = 0.01
    """The means' learning rate decays exponentially to this fraction of ``means_lr`` at the last step."""
    scales_lr: float = 5e-3
    """Adam learning rate of the log-scales."""
    quats_lr: float = 1e-3
    """Adam learning rate of the quaternions."""
    opacities_lr: float = 5e-2
    """Adam learning rate of the opacity logits."""
    sh0_lr: float = 2.5e-3
    """Adam learning rate of the DC colour coefficients."""
    shN_lr: float = 2.5e-3 / 20
    """Adam learning rate of the higher SH coefficients."""
    adam_eps: float = 1e-15
    """Adam epsilon (gsplat's)."""
    strategy: Literal["default", "mcmc"] = "default"
    """Densification: gsplat's DefaultStrategy (clone/split/prune/reset) or MCMCStrategy (CUDA only)."""
    cap_max: int = 1_000_000
    """Most Gaussians: MCMC's cap, and the CPU densifier's."""
    mcmc_opacity_reg: float = 0.01
    """MCMC only: L1 weight on the opacities."""
    mcmc_scale_reg: float = 0.01
    """MCMC only: L1 weight on the scales."""
    prune_opacity: float = 0.005
    """Densification: prune Gaussians below this opacity."""
    grow_grad2d: float = 0.0002
    """Densification: clone/split Gaussians whose mean screen-space gradient (NDC units) exceeds this."""
    grow_scale3d: float = 0.01
    """Densification: clone below this largest scale (times the scene scale), split above."""
    prune_scale3d: float = 0.1
    """Densification: after the first opacity reset, prune Gaussians larger than this (times the scene scale)."""
    refine_start: int = 500
    """Densification: first step of growing and pruning."""
    refine_stop: int = 15_000
    """Densification: no growing or pruning from this step on."""
    refine_every: int = 100
    """Densification: grow and prune every this many steps."""
    reset_every: int = 3_000
    """Densification: reset every opacity to twice ``prune_opacity`` every this many steps."""
    sheet_views: int = 6
    """Held-out views shown in the contact sheet ``test_views.png``."""
    sheet_tile_width: int = 320
    """Width in pixels of each tile of the contact sheet."""
    log_every: int = 10
    """Refresh the progress bar (one host/device synchronisation) every this many steps."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        for k in ("eval_steps", "background"):
            if k in d:
                d[k] = tuple(d[k])
        return TrainConfig(**d)
