"""Mask sources: per training view an instance mask set (ids arbitrary per view unless associated).

Specs (``realm field build --masks``):

* ``sim`` or ``sim:seed=S``: simulated SAM-like masks from a synthetic scene's ground truth
  (``gt_ids/<view>.png``) under the documented error model of :mod:`realm.sim` (an evaluation tool);
  any ``SimMaskConfig`` field may be set too (``sim:seed=0,min_region_px=8,boundary_px_max=1``);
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
from realm.models._types import InstanceMasks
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
    from realm.models._spec import parse_spec, sim_options

    names = list(cameras.names)
    ms = parse_spec(spec)
    if ms.kind == "sim":
        import dataclasses

        from realm.sim import SimMaskConfig, SimulatedMaskSource

        known = {f.name: type(f.default) for f in dataclasses.fields(SimMaskConfig)}
        opts = sim_options(ms, {"seed": int, **known}, "mask source")
        seed = int(opts.pop("seed", 0))
        gt_dir = root / "gt_ids"
        if not gt_dir.is_dir():
            raise ConfigError(
                f"--masks sim needs ground truth, and {gt_dir} does not exist (only synthetic scenes have it)"
            )
        maps = {}
        for n in names:
            p = gt_dir / f"{view_stem(n)}.png"
            if not p.is_file():
                raise SceneFormatError(p, "ground-truth id map missing for this training view")
            maps[n] = lambda p=p: read_id_map(p)
        src = SimulatedMaskSource(maps, seed=seed, cfg=SimMaskConfig(**opts))
        return MaskSet(list(src), False, src.name)
    if ms.kind == "sam3" and ms.target:
        from realm.models._sam3 import sam3_instance_masks

        model_dir, _, phrases = ms.target.partition("#")
        views = ((names[i], _training_image(cameras, i, "SAM 3 masks")) for i in range(len(cameras)))
        it3: Iterable[tuple[str, np.ndarray]] = views
        if progress:
            from realm._progress import track

            it3 = track(views, description="SAM 3 masks", total=len(cameras))
        masks = list(sam3_instance_masks(model_dir, it3, phrases=phrases.split(","), device=device))
        return MaskSet(masks, False, f"sam3:{Path(model_dir).name}" + (f"#{phrases}" if phrases else ""))
    if ms.kind == "sam":
        from realm.models import SamAutomaticMaskGenerator, SamBoxSegmenter

        model_dir = ms.target
        seg = SamBoxSegmenter(model_dir, device=device)
        amg = SamAutomaticMaskGenerator(seg)
        masks = []
        it: Iterable[int] = range(len(cameras))
        if progress:
            from realm._progress import track

            it = track(it, description="SAM automatic masks")
        for i in it:
            img = _training_image(cameras, i, "SAM masks")
            masks.append(InstanceMasks(view=names[i], ids=amg.generate_id_map(img), associated=False))
        return MaskSet(masks, False, f"sam:{Path(model_dir).name}")
    d = Path(ms.target)
    if ms.kind != "path" or not d.is_dir():
        raise ConfigError(
            f"--masks {spec!r}: expected 'sim', 'sam:MODEL_DIR', 'sam3:MODEL_DIR[#PHRASE,...]' or a folder of masks"
        )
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
