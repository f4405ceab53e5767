"""What to edit: a boolean per-Gaussian mask, loaded from ``mask3d.npy`` or produced by a query."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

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


def _as_bool_mask(array: Any, num_gaussians: int, *, what: str) -> tuple[np.ndarray | None, str]:
    """-> (mask, "") or (None, problem)."""
    if isinstance(array, Tensor):
        array = array.detach().cpu().numpy()
    a = np.asarray(array)
    if a.shape != (num_gaussians,):
        return (
            None,
            f"{what} has shape {a.shape}, expected ({num_gaussians},) for a scene of {num_gaussians} Gaussians",
        )
    if a.dtype == np.bool_:
        return a.copy(), ""
    if a.dtype.kind in "iuf":
        ok = (a == 0) | (a == 1)
        if not ok.all():
            bad = a[~ok][0]
            return None, f"{what} has dtype {a.dtype} with values other than 0/1 (e.g. {bad})"
        return a.astype(bool), ""
    return None, f"{what} has dtype {a.dtype}, expected bool or 0/1 integers"


def validate_mask(mask: Any, num_gaussians: int) -> Tensor:
    """An in-memory mask (array/tensor) -> (N,) bool CPU tensor; ConfigError if it does not fit."""
    m, problem = _as_bool_mask(mask, num_gaussians, what="target mask")
    if m is None:
        raise ConfigError(problem)
    return torch.from_numpy(m)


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
    scene: GaussianScene | None = None,
    query_options: dict[str, Any] | None = None,
) -> Target:
    """Exactly one of ``mask`` (a ``mask3d.npy`` path or an array) or ``query`` (a sentence).

    Query mode calls ``realm.agent.run_query(scene_path, query, field=field, mllm=mllm, **query_options)``
    (``mllm`` left to its default when None)
    (imported only here) and takes its ``mask3d`` (the return value itself when it is an array, else its
    ``mask3d`` attribute/key). ``scene`` (already loaded) gives N; otherwise the scene is loaded.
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
    try:
        from realm.agent import run_query  # type: ignore[attr-defined]
    except ImportError:
        raise ConfigError(
            "query mode needs realm.agent.run_query, which this installation does not have; pass --mask"
        ) from None
    opts = dict(query_options or {})
    if mllm is not None:
        opts["mllm"] = mllm
    out = run_query(scene_path, query, field=field, **opts)
    raw = out
    if not isinstance(out, np.ndarray | Tensor):
        raw = out.get("mask3d") if isinstance(out, dict) else getattr(out, "mask3d", None)
    if raw is None:
        raise ConfigError(f"realm.agent.run_query returned {type(out).__name__} without a mask3d")
    m = validate_mask(raw, n)
    if not bool(m.any()):
        raise ConfigError(f"the query {query!r} selected no Gaussian (the object was not found)")
    return Target(m, {"kind": "query", "query": query, "field": str(field), "mllm": _describe(mllm)})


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
