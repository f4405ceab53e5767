"""Identity field: per-Gaussian instance features from 2D masks made consistent across views."""

from realm.field._association import Association, associate, compact_ids
from realm.field._build import split_cameras as split_cameras
from realm.field._config import AssociationConfig, FieldTrainConfig
from realm.field._field import IdentityField, best_match_iou, label_purity
from realm.field._sources import MaskSet
from realm.field._train import train_field

__all__ = [
    "split_cameras",
    "Association",
    "AssociationConfig",
    "IdentityField",
    "MaskSet",
    "FieldTrainConfig",
    "associate",
    "best_match_iou",
    "compact_ids",
    "label_purity",
    "train_field",
]
