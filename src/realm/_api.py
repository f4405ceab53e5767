"""The front door: ``realm.load_scene``, ``realm.build_field``, ``realm.Agent``, ``realm.edit``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from realm.errors import ConfigError
from realm.field import IdentityField, LiftConfig
from realm.scene import LoadedScene


def build_field(
    scene: str | Path | LoadedScene,
    *,
    masks: str | None = None,
    out: str | Path,
    lift: LiftConfig = LiftConfig(),
    device: str = "auto",
    backend: str = "auto",
    progress: bool = True,
    log: Callable[[str], object] = print,
) -> IdentityField:
    """Build, save to ``out`` and return the identity field of ``scene`` (a path or
    :func:`realm.load_scene`'s result) from the 2D masks ``masks`` (required): ``'sam:DIR'`` (SAM
    automatic masks), a folder of masks, or a kind a plugin registered (``'sim[:seed=S]'``: SIMULATED
    masks, an evaluation tool reading a synthetic scene's ground truth), lifted onto the Gaussians by
    blend weight as ``lift`` says; ``log`` receives one line per step. The provenance (mask source, timings, held-out
    quality) is in ``field.provenance``."""
    from realm.field._build import build_field as _build
    from realm.models import model_choices

    if masks is None:
        raise ConfigError(f"realm.build_field needs masks= ({model_choices('masks')})")
    report = _build(
        scene,
        masks,
        out,
        lift=lift,
        device=device,
        backend=backend,
        progress=progress,
        log=log,
    )
    assert report.field is not None
    return report.field
