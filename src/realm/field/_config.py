"""Configuration of the identity field: association and training."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class AssociationConfig:
    """How per-view masks are linked into global objects through the 3D Gaussians."""

    surface: Literal["auto", "weights", "depth"] = "auto"
    """How a view's visible Gaussians are found: 'weights' (a Gaussian belongs to the mask holding most
    of its blend weight: from precomputed sparse weights when given, else from one backward pass of a
    render with a channel per mask, any backend), 'depth' (its projected centre lies in the mask and
    its depth agrees with the rendered depth; cheaper, less robust). 'auto' = 'weights'."""
    density_relative: bool = False
    """Thresholds relative to the scene's density instead of absolute: the weight floor is
    ``min_weight_fraction`` of the view's typical Gaussian weight (not ``min_weight_mass`` pixels), every
    Gaussian count is an ``*_area`` field in mask pixels' worth of Gaussians (not the ``*_gaussians``
    counts), neighbour links and id propagation keep to ``link_radius`` times the local spacing, and ids
    spread ring by ring (``propagate_rounds``). Meant for dense or trained scenes; off: the absolute rules
    that the surfel suite's figures were measured with."""
    min_weight_mass: float = 0.3
    """('weights', absolute) A Gaussian must carry at least this much blend weight (pixel units) in a mask."""
    min_weight_fraction: float = 0.015
    """('weights', ``density_relative``) A Gaussian must carry at least this share of the view's typical Gaussian weight in a
    mask (the mass-weighted median of every Gaussian's blend weight in the view, so the rule follows the
    density: a scene resampled to 10x Gaussians has 10x lighter Gaussians and a 10x lower bar)."""
    weight_share: float = 0.6
    """('weights') ...and at least this share of its weight in the whole view."""
    depth_tolerance: float = 0.03
    """A Gaussian is on the visible surface of a view when |z - rendered depth| <= this share of depth."""
    min_alpha: float = 0.5
    """Pixels whose rendered opacity is below this do not see any surface."""
    min_mask_gaussians: int = 8
    """(absolute) Masks with fewer visible Gaussians than this are ignored (too small to associate)."""
    min_mask_area: float = 60.0
    """(``density_relative``) Masks whose visible Gaussians are fewer than this many mask pixels' worth are ignored (too small to
    associate). Every Gaussian count of the association is given in these units, mask pixels' worth:
    the count times the scene's density unit, the median over views of visible (labelled) Gaussians per
    mask pixel (about 0.14 for the synthetic surfel rooms at 1x, so 60 pixels' worth is about 8
    Gaussians there, and 80 at 10x density)."""
    min_core_views: int = 10
    """Gaussians seen in fewer views than this take no part in the linking graph (their labels are too
    few to compare; they get an id afterwards from the masks they lie in)."""
    view_unit: float = 0.0
    """(``density_relative``) The density unit (visible Gaussians per mask pixel, see ``min_mask_area``)
    up to which ``min_core_views`` and ``min_common_views`` hold as given (0: fixed view counts). In a
    denser scene both scale by ``(view_unit / unit) ** view_exponent``: each training pixel then hides
    more Gaussians behind its own surface's nearest ones, so each Gaussian is labelled in fewer views
    (the small room's table: a median of 21 views at 1x, 13 at 10x), and fixed view counts would leave
    most of a dense scene out of the linking graph."""
    view_exponent: float = 0.25
    """(``density_relative``) See ``view_unit``: measured on the synthetic small room resampled to 10x
    (unit 0.2 -> 1.5, labelled views per Gaussian down by about 0.6 = 7.6 ** -0.25). The unit at 1x
    differs between scenes (0.2 for the small room, 0.9 for a plane of spheres seen from afar), so
    ``view_unit`` is a calibration of one scene, off by default."""
    graph_k: int = 8
    """Each labelled Gaussian is compared with its k nearest labelled neighbours in 3D (a neighbourhood
    in the scene's own spacing, whatever the density)."""
    link_radius: float = 2.0
    """(``density_relative``) A neighbour pair takes part only when its distance is at most this multiple of the local spacing
    of the denser of the two (each Gaussian's distance to its ``graph_k``-th neighbour): an isolated
    Gaussian (a floater in free space) links to no surface, and a Gaussian outside the bank takes an id
    only from a Gaussian of that id this near."""
    fill_votes: int = 0
    """(``density_relative``) A Gaussian that a view does not label (at high density most Gaussians are
    hidden behind their own surface's neighbours at the training resolution, so each is labelled in
    fewer views than at 1x) takes, in that view, the label most of its ``graph_k`` nearest neighbours
    within ``link_radius`` spacings carry there, when at least this many of them carry it (0: no fill).
    With 2 (and ``view_unit`` 0.2) the small room's labels hold far better at 10x (docs/BENCHMARKS.md),
    but on two touching objects the fill blurs their contact band (a sphere above a plane merges with
    it at 3x), so it is off by default."""
    min_common_views: int = 8
    """Two neighbours are compared only when both are visible in at least this many views."""
    link_agreement: float = 0.85
    """Clusters are joined (average linkage over the neighbour pairs between them) while their pairs lie
    in the same mask in at least this share of their common views, on average."""
    modal_min_gaussians: int = 30
    """(absolute) Two clusters that both have at least this many Gaussians are joined only if their
    majority masks also agree (``merge_agreement``); ``modal_min_area`` in relative mode."""
    modal_min_area: float = 210.0
    """(``density_relative``) Two clusters that both have at least this many mask pixels' worth of
    Gaussians (``min_mask_area``) are joined only if their majority masks also agree (``merge_agreement``): this stops chains of contact points (a bowl's base that the masks
    give to the table) from joining two objects."""
    modal_view_gaussians: int = 5
    """(absolute) A cluster's majority mask in a view counts only when at least this many of its
    Gaussians are labelled there."""
    modal_view_area: float = 35.0
    """(``density_relative``) A cluster's majority mask in a view counts only when at least this many mask pixels' worth of its
    Gaussians are labelled there."""
    merge_agreement: float = 0.5
    """Linked pieces are merged into one object when, over the views seeing both, their majority masks
    coincide at least this often (pieces of one object: nearly always; neighbours: only where the 2D
    segmenter merged them)."""
    merge_min_views: int = 3
    """Pieces are compared only when at least this many views see both."""
    min_piece_gaussians: int = 5
    """(absolute) Pieces smaller than this take no part in merging (and are dropped unless merged)."""
    min_piece_area: float = 35.0
    """(``density_relative``) Pieces of fewer mask pixels' worth of Gaussians take no part in merging (dropped unless merged)."""
    match_share: float = 0.7
    """A mask takes the id of the object owning at least this share of its Gaussians; masks straddling
    objects (e.g. two neighbours merged by the 2D segmenter) are left out of training."""
    min_owned_share: float = 0.3
    """...counting only masks of which at least this share of the Gaussians has an id at all."""
    leftover_share: float = 0.8
    """A mask opens a new object only when at least this share of its Gaussians belongs to no object."""
    propagate_share: float = 0.5
    """A Gaussian outside the bank takes an object's id only when masks assigned to that object hold it
    in at least this share of the views that label it (a wall Gaussian that a dilated mask of the
    object in front covers in a few views keeps no id, and may open its own object later)."""
    propagate_rounds: int = 8
    """(``density_relative``) Ids spread from the Gaussians that have one to their neighbours (``link_radius``) in at most this
    many rings per propagation."""
    min_object_gaussians: int = 20
    """(absolute) Objects left with fewer Gaussians than this after association are dropped."""
    min_object_area: float = 140.0
    """(``density_relative``) Objects left with fewer mask pixels' worth of Gaussians after association are dropped."""


@dataclass(frozen=True)
class FieldTrainConfig:
    """Training of per-Gaussian identity features and the linear classifier (geometry frozen)."""

    renderer: Literal["auto", "weights", "frozen", "render"] = "auto"
    """'weights': precompute each view's sparse blend weights once, then every step is a sparse matrix
    product (exact, far faster on the CPU); 'frozen': per view, set rasterisation up once and then only
    blend the features each step (gsplat's rasteriser on CUDA); 'render': rasterise every step.
    'auto': weights on the CPU, frozen on CUDA. On CUDA 'weights' takes the weights from gsplat's
    per-pixel lists and holds every view's weights in GPU memory (11.4 GB against 0.4 GB for 'frozen' on
    a 44k-Gaussian, 120-view scene, no faster). On the CPU a build is bitwise reproducible; on CUDA
    neither 'frozen' nor 'weights' is (measured on an H100: two builds differ by up to 0.005-0.007 in
    features, with the same held-out IoU to four digits; atomic adds in gsplat, index_add_, sparse
    products)."""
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
    bank_weight: float = 0.0
    """Weight of the bank loss: the cross-entropy of each sampled Gaussian's own classified feature
    against the id the association's bank gives it (``reg_samples`` Gaussians of the bank per
    ``reg_every`` steps; 0: off, the field learns from the id maps alone; masks given already associated
    have no bank, hence no bank loss). In a dense scene each
    Gaussian carries little of any training pixel, so the id maps alone train its feature poorly
    while the bank labels every one (docs/BENCHMARKS.md, density sweep)."""
    checkpoint_every: int = 500
    """Write a resumable checkpoint every this many steps (0 = only at the end)."""
    seed: int = 0
    """Seed of every random choice (feature init, view order, regularisation samples)."""
    progress_every: int = 20
    """The progress bar's loss is read (a device synchronisation) every this many steps."""
