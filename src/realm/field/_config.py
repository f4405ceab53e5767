"""Configuration of the identity field: association and training."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AssociationConfig:
    """How per-view masks are linked into global objects through the 3D Gaussians."""

    depth_tolerance: float = 0.03
    """A Gaussian is on the visible surface of a view when |z - rendered depth| <= this share of depth."""
    min_alpha: float = 0.5
    """Pixels whose rendered opacity is below this do not see any surface."""
    min_mask_gaussians: int = 8
    """Masks with fewer visible Gaussians than this are ignored (too small to associate)."""
    match_share: float = 0.5
    """A mask joins the object owning at least this share of its already-labelled Gaussians."""
    min_labelled_share: float = 0.15
    """...provided at least this share of the mask's Gaussians is already labelled; else a new object."""
    merge_share: float = 0.3
    """In one mask, two objects that each own at least this share of it 'co-occur' there."""
    merge_min_cooccur: int = 2
    """Objects co-occurring in at least this many masks..."""
    merge_ratio: float = 2.0
    """...and more than ``merge_ratio`` times as often as they are seen separated, are merged."""
    min_object_gaussians: int = 20
    """Objects left with fewer Gaussians than this after association are dropped."""
    passes: int = 2
    """Passes over the views (later passes re-assign every mask against the grown bank)."""


@dataclass(frozen=True)
class TrainConfig:
    """Training of per-Gaussian identity features and the linear classifier (geometry frozen)."""

    feature_dim: int = 16
    """Dimension of each Gaussian's identity feature."""
    steps: int = 1500
    """Optimisation steps (one batch of views per step)."""
    views_per_step: int = 2
    """Training views rendered per step."""
    max_side: int = 320
    """Training renders are downscaled so that their longer side is at most this many pixels."""
    lr_features: float = 0.02
    """Adam learning rate of the per-Gaussian features."""
    lr_classifier: float = 0.01
    """Adam learning rate of the linear classifier."""
    reg_weight: float = 1.0
    """Weight of the 3D regularisation (KL to k nearest neighbours)."""
    reg_every: int = 2
    """Apply the 3D regularisation every this many steps."""
    reg_k: int = 5
    """Number of nearest neighbours in the 3D regularisation."""
    reg_samples: int = 4096
    """Gaussians sampled per 3D-regularisation step."""
    reg_max_distance: float = 0.0
    """Neighbours farther than this (world units) are ignored; 0 = no limit."""
    checkpoint_every: int = 500
    """Write a resumable checkpoint every this many steps (0 = only at the end)."""
    seed: int = 0
    """Seed of every random choice (feature init, view order, regularisation samples)."""
