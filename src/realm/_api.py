"""The front door: ``realm.load_scene``, ``realm.build_field``, ``realm.Agent``, ``realm.edit``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from realm.field._field import IdentityField
from realm.scene import LoadedScene


def build_field(
    scene: str | Path | LoadedScene, *, out: str | Path, masks: str = "sim", **options: Any
) -> IdentityField:
    """Build, save to ``out`` and return the identity field of ``scene`` (a path or
    :func:`realm.load_scene`'s result) from the 2D masks ``masks``: ``'sim[:seed=S]'`` (SIMULATED masks,
    an evaluation tool reading a synthetic scene's ground truth), ``'sam:DIR'`` (SAM automatic masks) or
    a folder of masks. ``options``: ``assoc`` (:class:`realm.field.AssociationConfig`), ``train``
    (:class:`realm.field.TrainConfig`), ``device``, ``backend``, ``resume``, ``progress``, ``log``.
    The provenance (mask source, timings, held-out quality) is in ``field.provenance``."""
    from realm.field._build import build_field as _build

    report = _build(scene, masks, out, **options)
    assert report.field is not None
    return report.field
