"""What to edit: a boolean per-Gaussian mask, loaded from ``mask3d.npy`` or produced by a query."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from realm.edit._result import _as_bool_mask, validate_mask
from realm.errors import ConfigError, SceneFormatError
from realm.scene import GaussianScene


@dataclass(frozen=True)
class Target:
    """The Gaussians an edit applies to.

    Attributes:
        mask: (N,) bool tensor, True for the target's Gaussians.
        source: how the mask was obtained (``{"kind": "mask", "path": ..., "sha256": ...}`` or
            ``{"kind": "query", "query": ..., "field": ...}``), recorded in ``edit.json``.
    """

    mask: Tensor
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def count(self) -> int:
        return int(self.mask.sum())


def load_mask(path: str | Path, num_gaussians: int) -> Tensor:
    """Read and check a saved ``mask3d.npy`` -> (N,) bool tensor; SceneFormatError if unusable."""
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(path, "mask file does not exist")
    from realm._limits import load_npy

    a = load_npy(path)
    m, problem = _as_bool_mask(a, num_gaussians, what="mask")
    if m is None:
        raise SceneFormatError(path, problem)
    return torch.from_numpy(m)


def mask_sha256(mask: Tensor) -> str:
    """Hash of a boolean mask's bits (for edit records)."""
    return hashlib.sha256(np.packbits(mask.detach().cpu().numpy().astype(bool)).tobytes()).hexdigest()


def instance_mask(scene: GaussianScene, instance_id: int, *, attribute: str = "instance_id") -> Tensor:
    """(N,) bool mask of the Gaussians whose ``attributes[attribute] == instance_id``."""
    if attribute not in scene.attributes:
        raise ConfigError(
            f"scene has no per-Gaussian attribute {attribute!r} (has: {sorted(scene.attributes)})"
        )
    mask = scene.attributes[attribute].reshape(len(scene), -1)[:, 0] == int(instance_id)
    if not bool(mask.any()):
        raise ConfigError(f"no Gaussian has {attribute} == {instance_id}")
    return mask.cpu()


def resolve_target(
    scene_path: str | Path,
    *,
    mask: str | Path | np.ndarray | Tensor | None = None,
    query: str | None = None,
    field: str | Path | None = None,
    mllm: Any = None,
    sam: Any = None,
    scene: GaussianScene | None = None,
    query_options: dict[str, Any] | None = None,
    targets: str = "one",
) -> Target:
    """Exactly one of ``mask`` (a ``mask3d.npy`` path, an array or a query's result) or ``query`` (a
    sentence).

    Query mode asks ``realm.Agent(scene_path, field, grounder=mllm, segmenter=sam, **query_options)``
    (both required: the Agent's one-line error names the choices) and takes the result's
    ``mask3d``. ``scene`` (already loaded) gives N; otherwise the scene is loaded. ``targets``: the
    query's mode (``Agent.query(..., targets=)``); with "many" the mask is the union of every target.
    """
    if (mask is None) == (query is None):
        raise ConfigError("give exactly one target: a mask (--mask mask3d.npy) or a query (--query '...')")
    if scene is None:
        from realm.scene import load_scene  # lazily: the scene loader is a separate module

        scene = _gaussians_of(load_scene(scene_path))
    n = len(scene)
    if mask is not None:
        if isinstance(mask, str | Path):
            m = load_mask(mask, n)
            return Target(m, {"kind": "mask", "path": str(mask), "sha256": _file_sha(mask)})
        m = validate_mask(mask, n)
        return Target(m, {"kind": "mask", "path": None, "sha256": mask_sha256(m)})
    assert query is not None
    if not query.strip():
        raise ConfigError("the query is empty")
    if field is None:
        raise ConfigError("query mode needs an identity field (--field FIELD, from `realm field build`)")
    from realm.agent import Agent

    agent = Agent(scene_path, field, grounder=mllm, segmenter=sam, **(query_options or {}))
    result = agent.query(query, targets=targets)  # type: ignore[arg-type]
    m = validate_mask(result, n)
    if not bool(m.any()):
        why = f": {result.message}" if result.message else ""
        raise ConfigError(f"the query {query!r} selected no Gaussian (the object was not found{why})")
    source: dict[str, Any] = {"kind": "query", "query": query, "field": str(field), "mllm": _describe(mllm)}
    if targets != "one":
        source["targets_mode"] = targets
        source["target_ids"] = [t.id for t in getattr(result, "targets", [])]
    if sam is not None:
        source["sam"] = _describe(sam)
    return Target(m, source)


def _gaussians_of(loaded: Any) -> GaussianScene:
    """``load_scene`` may return a GaussianScene or a bundle holding one (``.gaussians``)."""
    if isinstance(loaded, GaussianScene):
        return loaded
    g = getattr(loaded, "gaussians", None)
    if isinstance(g, GaussianScene):
        return g
    raise ConfigError(f"the scene loader returned {type(loaded).__name__} without Gaussians")


def _file_sha(path: str | Path) -> str:
    from realm._util import file_sha256

    return file_sha256(path)


def _describe(mllm: Any) -> str | None:
    if mllm is None or isinstance(mllm, str):
        return mllm
    return getattr(mllm, "name", type(mllm).__name__)
