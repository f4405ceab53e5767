"""Identity field: per-Gaussian instance features from 2D masks made consistent across views."""

from realm.field._association import Association, associate, compact_ids
from realm.field._config import AssociationConfig, TrainConfig
from realm.field._field import IdentityField, best_match_iou, label_purity
from realm.field._train import train_field

__all__ = [
    "Association",
    "AssociationConfig",
    "IdentityField",
    "TrainConfig",
    "associate",
    "best_match_iou",
    "compact_ids",
    "label_purity",
    "train_field",
]
