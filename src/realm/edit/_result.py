"""The outcome of an edit: the new scene plus a record of what changed."""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from realm.errors import ConfigError
from realm.scene import GaussianScene


@dataclass(frozen=True)
class EditResult:
    """An edited scene and how its rows relate to the original.

    Attributes:
        scene: the edited scene (N_out Gaussians).
        record: JSON-able description (operation, parameters, counts, timings, input hashes) written
            to ``edit.json``.
        source_index: (N_out,) int64, the original row each output row comes from, -1 for added rows.
            Kept original rows appear in their original order.
        modified: (N_out,) bool, True where a row's values differ from its source row (restyled rows)
            or the row is new. Rows with ``source_index >= 0 & ~modified`` are bit-identical copies.
    """

    scene: GaussianScene
    record: dict[str, Any]
    source_index: Tensor
    modified: Tensor

    def __post_init__(self) -> None:
        n = len(self.scene)
        assert self.source_index.shape == (n,), (self.source_index.shape, n)
        assert self.modified.shape == (n,), (self.modified.shape, n)

    @property
    def untouched(self) -> Tensor:
        """(N_out,) bool: output rows that are unchanged copies of original rows."""
        return (self.source_index >= 0) & ~self.modified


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
    """An in-memory mask ((N,) bool or 0/1 array or tensor, or a query's result: its ``mask3d``) ->
    (N,) bool CPU tensor; ConfigError if it does not fit."""
    from realm.agent import QueryResult

    if isinstance(mask, QueryResult):
        mask = mask.mask3d
    m, problem = _as_bool_mask(mask, num_gaussians, what="target mask")
    if m is None:
        raise ConfigError(problem)
    return torch.from_numpy(m)


def check_mask(scene: GaussianScene, mask: Any) -> Tensor:
    """The target of an edit (see :func:`validate_mask`) -> (N,) bool mask on the scene's device;
    ConfigError if it does not fit or is empty."""
    m = validate_mask(mask, len(scene))
    if not bool(m.any()):
        raise ConfigError("the target mask selects no Gaussian")
    return m.to(scene.device)


def scene_sha256(scene: GaussianScene) -> str:
    """Hash of the scene's Gaussian tensors (means, quats, log-scales, opacities, SH), for records."""
    h = hashlib.sha256()
    for t in (scene.means, scene.quats, scene.log_scales, scene.opacity_logits, scene.sh):
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def config_dict(cfg: Any) -> dict[str, Any]:
    """A frozen dataclass config -> plain JSON-able dict (nested dataclasses flattened to dicts)."""
    return {
        k: (config_dict(v) if dataclasses.is_dataclass(v) else v) for k, v in dataclasses.asdict(cfg).items()
    }


def base_record(operation: str, scene: GaussianScene, mask: Tensor) -> dict[str, Any]:
    from realm.edit._target import mask_sha256

    return {
        "operation": operation,
        "num_gaussians_before": len(scene),
        "target_count": int(mask.sum()),
        "inputs": {"scene_tensors_sha256": scene_sha256(scene), "mask_sha256": mask_sha256(mask)},
    }
