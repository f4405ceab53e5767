"""``realm field build``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm.field._config import AssociationConfig, TrainConfig


def build(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    masks: str = "sim",
    out: Path = Path("field"),
    assoc: AssociationConfig = AssociationConfig(),
    train: TrainConfig = TrainConfig(),
    device: str = "auto",
    backend: str = "auto",
    resume: bool = False,
) -> int:
    """Build an identity field for the 3DGS scene at PATH.

    Args:
        path: scene path (folder with a 3DGS PLY and cameras).
        masks: mask source: 'sim[:seed=S]' (simulated, synthetic scenes only), 'sam:MODEL_DIR', or a folder.
        out: output folder of the field (field.json + tensors.pt).
        device: 'auto', 'cpu' or 'cuda[:i]'.
        backend: renderer backend: 'auto', 'torch' or 'gsplat'.
        resume: continue from OUT/checkpoint.pt when present.
    """
    from realm.field._build import build_field
    from realm.models import is_simulated

    if is_simulated(masks):
        print(
            "note: --masks sim uses SIMULATED masks (an evaluation tool reading ground truth), not a real model"
        )
    rep = build_field(
        path, masks, out, assoc=assoc, train=train, device=device, backend=backend, resume=resume
    )
    print(f"wrote {rep.field_path} ({rep.num_ids} ids from {rep.num_views} views)")
    return 0


COMMANDS = {"build": build}
