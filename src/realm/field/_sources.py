"""Mask sources: per training view an instance mask set (ids arbitrary per view unless associated).

Specs (``realm field build --masks``), looked up in the model registry (role "masks",
:mod:`realm.models._registry`), where this module registers the two below and plugins add theirs (the
simulated masks of synthetic scenes, ``sim[:seed=S,...]``, an evaluation tool):

* ``sam:MODEL_DIR``: SAM automatic mask generation (transformers) on the training images;
* ``sam3:MODEL_DIR``: SAM 3 automatic masks (its tracker prompted with a point grid) on the training
  images; ``sam3:MODEL_DIR#PHRASE,PHRASE,...``: SAM 3 concept masks, every instance of each phrase;
* ``DIR``: masks on disk, matched to views by file stem:
  ``DIR/<stem>.png`` grey-level id maps (Gaussian Grouping's ``object_mask/``, already associated
  across views unless ``DIR/masks.json`` says ``{"associated": false}``), or ``DIR/<stem>/*.png``
  binary masks per view (never associated; later files overwrite earlier ones where they overlap).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from realm._io import read_id_map, view_stem
from realm._limits import read_image, read_json
from realm.errors import ConfigError, SceneFormatError
from realm.models import (
    BuildContext,
    InstanceMasks,
    ModelSpec,
    model_choices,
    parse_spec,
    register_model,
    registration,
)
from realm.scene import Cameras


@dataclass(frozen=True)
class MaskSet:
    """The masks of every training view, aligned with the cameras."""

    masks: list[InstanceMasks]
    associated: bool
    description: str
    """Human-readable source (e.g. 'simulated-masks(seed=0)'), recorded in the field's provenance."""


def load_masks(
    spec: str, root: Path, cameras: Cameras, *, progress: bool = True, device: str = "auto"
) -> MaskSet:
    """Open the mask source ``spec`` for ``cameras`` of the scene at ``root``."""
    ms = parse_spec(spec)
    reg = registration("masks", ms.kind)
    if reg is None:
        raise ConfigError(f"--masks {spec!r}: expected {model_choices('masks')}")
    ctx = BuildContext(device=device, scene_root=root, cameras=cameras, progress=progress)
    return reg.builder(ms, ctx)


def _sam_masks(ms: ModelSpec, ctx: BuildContext) -> MaskSet:
    """SAM automatic masks of every training image."""
    from realm.models import SamAutomaticMaskGenerator, SamBoxSegmenter

    cameras = ctx.cameras
    names = list(cameras.names)
    model_dir = ms.target
    seg = SamBoxSegmenter(model_dir, device=ctx.device)
    amg = SamAutomaticMaskGenerator(seg)
    masks = []
    it: Iterable[int] = range(len(cameras))
    if ctx.progress:
        from realm._progress import track

        it = track(it, description="SAM automatic masks")
    for i in it:
        img = _training_image(cameras, i, "SAM masks")
        masks.append(InstanceMasks(view=names[i], ids=amg.generate_id_map(img), associated=False))
    return MaskSet(masks, False, f"sam:{Path(model_dir).name}")


def _sam3_masks(ms: ModelSpec, ctx: BuildContext) -> MaskSet:
    """SAM 3 automatic masks ('sam3:MODEL_DIR') or concept masks ('sam3:MODEL_DIR#PHRASE,...') of every
    training image."""
    from realm.models import sam3_instance_masks

    cameras = ctx.cameras
    names = list(cameras.names)
    model_dir, _, phrases = ms.target.partition("#")
    if not model_dir:
        raise ConfigError(f"--masks {ms.text!r}: 'sam3:' needs a model directory, e.g. sam3:/models/sam3")
    views = ((names[i], _training_image(cameras, i, "SAM 3 masks")) for i in range(len(cameras)))
    it3: Iterable[tuple[str, np.ndarray]] = views
    if ctx.progress:
        from realm._progress import track

        it3 = track(views, description="SAM 3 masks", total=len(cameras))
    masks = list(sam3_instance_masks(model_dir, it3, phrases=phrases.split(","), device=ctx.device))
    return MaskSet(masks, False, f"sam3:{Path(model_dir).name}" + (f"#{phrases}" if phrases else ""))


def _folder_masks(ms: ModelSpec, ctx: BuildContext) -> MaskSet:
    """Masks on disk (see the module docstring)."""
    names = list(ctx.cameras.names)
    d = Path(ms.target)
    if not d.is_dir():
        raise ConfigError(f"--masks {ms.text!r}: expected {model_choices('masks')}")
    associated = True
    meta = d / "masks.json"
    if meta.is_file():
        doc = read_json(meta)
        if not isinstance(doc, dict):
            raise SceneFormatError(meta, "expected a JSON object")
        associated = bool(doc.get("associated", True))
    masks = []
    for n in names:
        png, folder = d / f"{view_stem(n)}.png", d / view_stem(n)
        if png.is_file():
            masks.append(InstanceMasks(view=n, ids=read_id_map(png), associated=associated))
        elif folder.is_dir():
            files = sorted(folder.glob("*.png"))
            ids = None
            for k, f in enumerate(files, start=1):
                m = read_id_map(f) > 127
                ids = np.zeros(m.shape, np.int32) if ids is None else ids
                if ids.shape != m.shape:
                    raise SceneFormatError(
                        f, f"mask size {m.shape[::-1]} differs from the view's other masks {ids.shape[::-1]}"
                    )
                ids[m] = k
            if ids is None:
                raise SceneFormatError(folder, "no PNG masks in this view's folder")
            masks.append(InstanceMasks(view=n, ids=ids, associated=False))
        else:
            raise SceneFormatError(
                d, f"no masks for view {n!r} (expected {png.name} or a folder {folder.name}/)"
            )
    any_unassoc = any(not m.associated for m in masks)
    return MaskSet(masks, not any_unassoc, f"dir:{d.name}")


def _training_image(cameras: Cameras, i: int, what: str) -> np.ndarray:
    """Training image ``i`` as (H, W, 3) uint8 RGB; SceneFormatError naming it when it is missing."""
    image_path = cameras.image_paths[i]
    if image_path is None or not Path(image_path).is_file():
        raise SceneFormatError(
            image_path or cameras.names[i], f"training image missing ({what} need the images)"
        )
    return read_image(image_path, "RGB")


register_model("masks", "sam", _sam_masks, syntax="sam:MODEL_DIR")
register_model("masks", "sam3", _sam3_masks, syntax="sam3:MODEL_DIR[#PHRASE,...]")
register_model("masks", "path", _folder_masks, syntax="a folder of masks")
