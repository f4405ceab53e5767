"""``realm field build``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm.exec import ExecConfig
from realm.field._config import LiftConfig


def build(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    masks: str = "sim",
    out: Path = Path("field"),
    lift: LiftConfig = LiftConfig(),
    device: str = "auto",
    backend: str = "auto",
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
        lift: how the masks are lifted onto the Gaussians (by blend weight).
        device: 'auto', 'cpu' or 'cuda[:i]'.
        backend: renderer backend: 'auto', 'torch' or 'gsplat'.
    """
    from realm.exec import FieldSpec, is_dataset_root
    from realm.field._build import build_field
    from realm.models import is_simulated

    if is_dataset_root(path):
        from realm.cli._dataset import field_dataset

        spec = FieldSpec(masks=masks, lift=lift)
        return field_dataset(path, out=out, spec=spec, ex=ex, device=device, backend=backend)
    if ex.ray is not None:
        from realm.errors import ConfigError

        raise ConfigError(f"{path}: --ray runs the scenes of a dataset root; this is one scene")
    if is_simulated(masks):
        print(
            "note: --masks sim uses SIMULATED masks (an evaluation tool reading ground truth), not a real model"
        )
    rep = build_field(path, masks, out, lift=lift, device=device, backend=backend)
    print(f"wrote {rep.field_path} ({rep.num_ids} ids from {rep.num_views} views)")
    return 0


COMMANDS = {"build": build}
