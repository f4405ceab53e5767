"""Configuration of the identity field: how 2D masks are lifted onto the Gaussians."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LiftConfig:
    """How per-view masks are lifted onto the Gaussians by blend weight (:func:`realm.field.lift_masks`).

    Every weight is a blend weight ``alpha * T`` in pixels at the lifting resolution (``max_side``), so no
    rule depends on how many Gaussians a scene has or how opaque each one is."""

    max_side: int = 320
    """Views are lifted at a resolution whose longer side is at most this many pixels."""

    seen_share: float = 0.1
    """A view sees a Gaussian when the Gaussian's blend weight there is at least this share of its weight
    in its best view (the weight is in pixels, so the rule is the same at any density)."""
    core_share: float = 0.5
    """In matching masks, a Gaussian counts for a mask only in the views where at least this share of
    its weight falls inside it: a Gaussian straddling two masks (a large faint one over a corner, an
    edge Gaussian) says nothing about which masks are one object."""
    overlap_share: float = 0.3
    """Two masks of different views are compared only when each puts at least this share of its blend
    weight on Gaussians that the other's view sees (otherwise the pair says nothing: views of two
    sides of an object, or of two ends of a wall)."""
    link_affinity: float = 0.5
    """Clusters of masks are joined (average linkage) while the mean affinity of their compared pairs is
    at least this. A pair's affinity is the smaller of the two shares of one mask's weight, seen from the
    other's view, that falls inside the other (one object: about 0.8-1; a mask two objects merged into,
    or half of a split one, against either part: about 0.5 or less)."""
    link_support: float = 0.5
    """...and only over at least this many compared pairs per mask of the smaller cluster."""
    merge_affinity: float = 0.5
    """Clusters that share no view are then joined while their affinity, each cluster pooled over its
    views as one mask, is at least this (the pieces of a large object seen from all sides)."""
    adjacent_share: float = 0.35
    """Clusters that no view shows together are joined when at least this share of one's 3D contact
    with other clusters is with the other (``realm.field._lifting.join_adjacent``; above 1: never)."""
    min_views: int = 2
    """A cluster becomes an object only when its masks come from at least this many views."""
    label_share: float = 0.5
    """A Gaussian takes the object holding at least this share of its blend weight over every view
    (inside that object's masks, against inside other objects' masks and on unmasked pixels); below it
    the Gaussian is ambiguous and belongs to no object."""
    reassign_rounds: int = 3
    """Rounds of re-deciding every mask's object from the Gaussians' labels, then voting again."""
    mask_runner_up: float = 0.4
    """In re-deciding, a mask whose affinity to a second object reaches this belongs to none (a mask
    that two objects were merged into, 60 / 40, has affinities of about 0.77 and 0.63)."""
    min_object_weight: float = 20.0
    """Objects whose Gaussians carry less blend weight than this inside the object's masks (pixels,
    summed over the views) are dropped: a cluster of masks that two objects were merged into, or a
    recurring fragment, wins little or nothing of their Gaussians."""
    cover_share: float = 0.5
    """A mask of one object that covers at least this share of another object's blend weight in its view
    (the labelled Gaussians of that object) is a merge of the two (the 2D segmenter joined a cup to its
    table): it votes for no Gaussian, so it cannot pull the covered object into the one it belongs to."""
    cover_rounds: int = 3
    """Rounds of finding merged masks from the labels and voting again without them."""
    cover_min_weight: float = 30.0
    """...counting only objects that carry at least this much blend weight (pixels) in the view."""
    unseen_weight: float = 0.05
    """A Gaussian whose blend weight over all training views is below this many pixels is unseen (see
    :func:`realm.field._lifting.fill_unseen`)."""
    fill_k: int = 8
    """Nearest Gaussians in 3D that count as a Gaussian's neighbours (``adjacent_share``); an unseen
    Gaussian looks at them..."""
    fill_share: float = 0.5
    """...and takes the label that at least this share of them carry..."""
    fill_rounds: int = 4
    """...in at most this many rings from the seen Gaussians (0: unseen Gaussians keep no label)."""
    sharpness: float = 10.0
    """The field's classifier: logits are this times a pixel's (or Gaussian's) label shares."""
