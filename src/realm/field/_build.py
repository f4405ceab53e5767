"""``realm field build``: masks -> lifting by blend weight -> a saved identity field."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._io import read_id_map, resize_nearest, view_stem
from realm._limits import load_npy
from realm._util import file_sha256, resolve_device
from realm.errors import ConfigError
from realm.field._config import LiftConfig
from realm.field._field import IdentityField, best_match_iou, label_purity
from realm.field._lifting import labels_field, lift_masks
from realm.field._sources import load_masks
from realm.scene import Cameras, LoadedScene


@dataclass(frozen=True)
class BuildReport:
    """What :func:`build_field` made."""

    field_path: Path
    """The saved field folder (field.json + tensors.pt)."""
    num_ids: int
    """Global instance ids of the field."""
    num_views: int
    """Training views whose masks it learnt from."""
    timings: dict[str, float]
    """Seconds per step (load, masks, lifting, quality)."""
    quality: dict[str, Any] | None
    """Held-out figures when the scene has ground truth (synthetic scenes), else None."""
    field: IdentityField | None = None
    """The field itself (as saved)."""


def read_split(root: Path) -> dict[str, list[str]] | None:
    p = root / "split.json"
    if not p.is_file():
        return None
    s = json.loads(p.read_text())
    return {"train": list(s.get("train", [])), "test": list(s.get("test", []))}


def split_cameras(cameras: Cameras, root: Path) -> tuple[Cameras, Cameras | None]:
    """(train, test) cameras by ``split.json`` (names or stems); all cameras train when absent."""
    split = read_split(root)
    if split is None:
        return cameras, None
    stems = [view_stem(n) for n in cameras.names]
    tr = {view_stem(n) for n in split["train"]}
    te = {view_stem(n) for n in split["test"]}
    itr = [i for i, s in enumerate(stems) if s in tr]
    ite = [i for i, s in enumerate(stems) if s in te]
    if not itr:
        raise ConfigError(f"{root / 'split.json'}: no training view matches the scene's cameras")
    return cameras[itr], (cameras[ite] if ite else None)


def held_out_quality(
    field: IdentityField, scene, test: Cameras | None, root: Path, *, backend: str = "auto"
) -> dict[str, Any] | None:
    """Rendered id maps on held-out views against ground truth (mean best-match IoU per GT instance)
    and per-Gaussian label purity, when ``gt_ids/`` and ``gaussian_ids.npy`` exist."""
    gt_dir = root / "gt_ids"
    if test is None or not gt_dir.is_dir():
        return None
    gts, preds = [], []
    for i in range(len(test)):
        p = gt_dir / f"{view_stem(test.names[i])}.png"
        if not p.is_file():
            continue
        gt = read_id_map(p)
        cam = test[i].resized_to(gt.shape[1], gt.shape[0])
        pred = field.render_ids(scene, cam, backend=backend)[0].cpu().numpy()
        gts.append(gt)
        preds.append(pred)
    if not gts:
        return None
    per = best_match_iou(preds, gts)
    q: dict[str, Any] = {
        "held_out_views": len(gts),
        "best_match_iou_mean": float(np.mean(list(per.values()))) if per else 0.0,
        "best_match_iou_per_instance": {str(k): round(v, 4) for k, v in sorted(per.items())},
    }
    gid = root / "gaussian_ids.npy"
    if gid.is_file():
        g = load_npy(gid)
        if len(g) == field.num_gaussians:
            q["label_purity"] = label_purity(field.gaussian_labels().cpu().numpy(), g)
    return q


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MB (Linux reports ``ru_maxrss`` in kB)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def build_field(
    path: str | Path | LoadedScene,
    masks: str,
    out: str | Path,
    *,
    lift: LiftConfig = LiftConfig(),
    device: str = "auto",
    backend: str = "auto",
    progress: bool = True,
    log=print,
) -> BuildReport:
    """Build the identity field of the 3DGS scene ``path`` (a scene path or a loaded scene) from the mask
    source ``masks`` ('sam:DIR', a mask folder, or a plugin's kind such as the SIMULATED 'sim') and save
    it to ``out``: the masks are lifted onto the Gaussians by blend weight (:func:`realm.field.lift_masks`,
    one render per view) and the field's features are the Gaussians' labels themselves."""
    from realm.scene import load_scene

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded = path if isinstance(path, LoadedScene) else load_scene(path)
    if loaded.gaussians is None:
        raise ConfigError(f"{loaded.root}: no 3DGS PLY found; the identity field needs a trained 3DGS scene")
    dev = resolve_device(device)
    scene = loaded.gaussians.to(dev)
    root = Path(loaded.root)
    train_cams, test_cams = split_cameras(loaded.cameras, root)
    t["load"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ms = load_masks(masks, root, train_cams, progress=progress, device=str(dev))
    small = train_cams.fit_max_side(lift.max_side)
    id_maps = [
        resize_nearest(m.ids, height=int(small.height[i]), width=int(small.width[i]))
        for i, m in enumerate(ms.masks)
    ]
    t["masks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    lifting = lift_masks(
        scene, small, id_maps, cfg=lift, backend=backend, progress=progress, associated=ms.associated
    )
    t["lifting"] = time.perf_counter() - t0
    log(
        f"masks: {ms.description}, {len(id_maps)} views, {lifting.num_objects} global ids"
        + ("" if ms.associated else " after lifting")
    )
    if lifting.num_objects < 1:
        raise ConfigError(f"{masks}: no object found in the masks (all empty, too small or unmatched)")
    field = labels_field(lifting, sharpness=lift.sharpness)
    counts = np.bincount(lifting.labels, minlength=lifting.num_objects + 1)
    field.ids = [{"id": k, "gaussians": int(counts[k])} for k in range(1, lifting.num_objects + 1)]
    scene_sha = file_sha256(loaded.ply_path) if loaded.ply_path else None
    field.provenance = {
        "scene": str(Path(loaded.root if isinstance(path, LoadedScene) else path).resolve().name),
        "scene_format": loaded.format,
        "scene_sha256": scene_sha,
        "num_gaussians": scene.num_gaussians,
        "mask_source": ms.description,
        "associated_by": "given" if ms.associated else "realm.field.lift_masks",
        "train_views": list(train_cams.names),
        "lift": asdict(lift),
        "unlabelled_gaussians": int(counts[0]),
        "device": str(dev),
        "torch": torch.__version__,
    }
    t0 = time.perf_counter()
    quality = held_out_quality(field, scene, test_cams, root, backend=backend)
    t["quality"] = time.perf_counter() - t0
    field.provenance["timings_s"] = {k: round(v, 3) for k, v in t.items()}
    field.provenance["peak_rss_mb"] = peak_rss_mb()
    if quality is not None:
        field.provenance["quality"] = quality
    field.save(out)
    if quality is not None:
        log(f"held-out best-match IoU: {quality['best_match_iou_mean']:.3f}")
        if "label_purity" in quality:
            log(f"per-Gaussian label purity: {quality['label_purity']:.3f}")
    return BuildReport(Path(out), lifting.num_objects, len(id_maps), t, quality, field)
