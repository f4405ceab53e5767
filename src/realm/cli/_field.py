"""``realm field build``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm.exec import ExecConfig
from realm.field._config import AssociationConfig, FieldTrainConfig


def build(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    masks: str = "sim",
    out: Path = Path("field"),
    assoc: AssociationConfig = AssociationConfig(),
    train: FieldTrainConfig = FieldTrainConfig(),
    device: str = "auto",
    backend: str = "auto",
    resume: bool = False,
    ex: Annotated[ExecConfig, tyro.conf.OmitArgPrefixes] = ExecConfig(),
) -> int:
    """Build an identity field for the 3DGS scene at PATH.

    PATH may also be a dataset root (a folder of scene folders, or a .txt list of them): each scene is
    one task (in this process, or on Ray with --ray [ADDRESS]) and its field goes to OUT/<scene>; fields
    already there from the same scene and options are kept, so a rerun resumes.

    Args:
        path: scene path (folder with a 3DGS PLY and cameras), or a dataset root.
        masks: mask source: 'sim[:seed=S]' (simulated, synthetic scenes only), 'sam:MODEL_DIR', 'sam3:MODEL_DIR' (automatic masks) or 'sam3:MODEL_DIR#PHRASE,...' (concept masks), or a folder.
        out: output folder of the field (field.json + tensors.pt); of a dataset root: the per-scene fields.
        device: 'auto', 'cpu' or 'cuda[:i]'.
        backend: renderer backend: 'auto', 'torch' or 'gsplat'.
        resume: continue from OUT.checkpoint.pt (beside OUT) when present; refused when it belongs to
            another scene, mask source or training config.
    """
    from realm.exec import FieldSpec, is_dataset_root
    from realm.field._build import build_field
    from realm.models import is_simulated

    if is_dataset_root(path):
        from realm.cli._dataset import field_dataset

        spec = FieldSpec(masks=masks, assoc=assoc, train=train)
        return field_dataset(path, out=out, spec=spec, ex=ex, device=device, backend=backend)
    if ex.ray is not None:
        from realm.errors import ConfigError

        raise ConfigError(f"{path}: --ray runs the scenes of a dataset root; this is one scene")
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
