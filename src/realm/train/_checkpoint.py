"""Resumable checkpoints: parameters, Adam moments, densifier state and the step, in one atomic file."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from realm._util import atomic_path
from realm.errors import SceneFormatError

CHECKPOINT = Path("ckpts") / "ckpt.pt"
"""The checkpoint's path inside the output folder (one file, replaced atomically)."""


def save_checkpoint(
    out: Path,
    *,
    step: int,
    params: torch.nn.ParameterDict,
    optimizers: Mapping[str, torch.optim.Optimizer],
    strategy_state: dict[str, Any],
    extra: dict[str, Any],
) -> Path:
    """Write the state after ``step`` completed steps; the previous checkpoint stays until the new one is whole."""
    path = out / CHECKPOINT
    blob = {
        "step": step,
        "params": {k: v.detach().cpu() for k, v in params.items()},
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
        "strategy_state": {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in strategy_state.items()},
        "extra": extra,
    }
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)
    return path


def load_checkpoint(out: Path) -> dict[str, Any]:
    """The checkpoint of the output folder ``out`` (SceneFormatError when there is none or it is unreadable)."""
    path = out / CHECKPOINT
    if not path.is_file():
        raise SceneFormatError(path, "no checkpoint to resume from")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a foreign or damaged file
        raise SceneFormatError(path, f"cannot read the checkpoint ({type(e).__name__})") from None
