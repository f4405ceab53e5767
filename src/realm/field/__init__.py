"""Identity field: a label per Gaussian, lifted from 2D instance masks by blend weight."""

from realm.field._build import split_cameras as split_cameras
from realm.field._config import LiftConfig
from realm.field._field import IdentityField, best_match_iou, label_purity
from realm.field._lifting import Lifting, labels_field, lift_masks
from realm.field._sources import MaskSet

__all__ = [
    "split_cameras",
    "IdentityField",
    "LiftConfig",
    "Lifting",
    "MaskSet",
    "best_match_iou",
    "label_purity",
    "labels_field",
    "lift_masks",
]
