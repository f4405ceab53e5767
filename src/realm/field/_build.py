"""``realm field build``: masks -> association -> training -> a saved identity field."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._io import read_id_map, resize_nearest, view_stem
from realm._limits import load_npy
from realm._util import file_sha256, json_dumps, resolve_device
from realm.errors import ConfigError
from realm.field._association import associate, compact_ids
from realm.field._config import AssociationConfig, FieldTrainConfig
from realm.field._field import IdentityField, best_match_iou, label_purity
from realm.field._sources import load_masks
from realm.field._train import train_field, training_cameras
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
    """Seconds per step (load, masks, weights, association, train, quality)."""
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


def checkpoint_path(out: str | Path) -> Path:
    """The resumable training checkpoint of a field build into ``out``: ``<out>.checkpoint.pt`` beside the
    folder (never inside it, so an interrupted build leaves ``out`` as it was)."""
    out = Path(out)
    return out.parent / f"{out.name}.checkpoint.pt"


def build_field(
    path: str | Path | LoadedScene,
    masks: str,
    out: str | Path,
    *,
    assoc: AssociationConfig = AssociationConfig(),
    train: FieldTrainConfig = FieldTrainConfig(),
    device: str = "auto",
    backend: str = "auto",
    resume: bool = False,
    progress: bool = True,
    log=print,
) -> BuildReport:
    from realm.scene import load_scene

    """Build the identity field of the 3DGS scene ``path`` (a scene path or a loaded scene) from the mask
    source ``masks`` ('sim[:seed=S]', 'sam:DIR' or a mask folder) and save it to ``out``."""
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
    small = training_cameras(train_cams, train.max_side)
    id_maps = [
        resize_nearest(m.ids, height=int(small.height[i]), width=int(small.width[i]))
        for i, m in enumerate(ms.masks)
    ]
    t["masks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    weights = None
    train_on_weights = train.renderer == "weights" or (train.renderer == "auto" and dev.type != "cuda")
    # sparse blend weights: from the reference rasteriser on the CPU (cheap at training resolution),
    # from gsplat's per-pixel lists on CUDA ('weights' there is opt-in: it holds every view's weights in
    # GPU memory; 'auto' on CUDA gets the per-mask weight masses from one gsplat backward pass per view
    # and blends features with gsplat every step)
    if train_on_weights:
        from realm.render._weights import view_blend_weights

        weights = view_blend_weights(scene, small, backend=backend)
        log(f"blend weights of {len(small)} views: {sum(w.nnz for w in weights) / 1e6:.1f}M non-zeros")
    t["weights"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if ms.associated:
        id_maps, num_ids, _ = compact_ids(id_maps)
        sets = None
    else:
        a = associate(scene, small, id_maps, cfg=assoc, backend=backend, weights=weights, progress=progress)
        id_maps, num_ids, sets = a.id_maps, a.num_objects, a.gaussian_sets
    t["association"] = time.perf_counter() - t0
    log(
        f"masks: {ms.description}, {len(id_maps)} views, {num_ids} global ids"
        + ("" if ms.associated else " after association")
    )

    out = Path(out)
    ckpt = checkpoint_path(out)
    scene_sha = file_sha256(loaded.ply_path) if loaded.ply_path else None
    fingerprint = hashlib.sha256(
        json_dumps(
            {
                "scene_sha256": scene_sha,
                "num_gaussians": scene.num_gaussians,
                "mask_source": ms.description,
                "train_views": list(train_cams.names),
                "num_ids": num_ids,
                "association": asdict(assoc),
                "train": {k: v for k, v in asdict(train).items() if k not in ("steps", "checkpoint_every")},
            },
            sort_keys=True,
        ).encode()
    ).hexdigest()
    t0 = time.perf_counter()
    field = train_field(
        scene,
        small,
        id_maps,
        num_ids,
        cfg=train,
        backend=backend,
        checkpoint=ckpt,
        resume=resume,
        fingerprint=fingerprint,
        progress=progress,
        bank=sets,
    )
    t["train"] = time.perf_counter() - t0
    labels = field.gaussian_labels().cpu().numpy()
    counts = np.bincount(labels, minlength=num_ids + 1)
    field.ids = [
        {
            "id": k,
            "gaussians": int(counts[k]),
            "bank_gaussians": int(len(sets[k])) if sets and k in sets else None,
        }
        for k in range(1, num_ids + 1)
    ]
    field.provenance = {
        "scene": str(Path(loaded.root if isinstance(path, LoadedScene) else path).resolve().name),
        "scene_format": loaded.format,
        "scene_sha256": scene_sha,
        "num_gaussians": scene.num_gaussians,
        "mask_source": ms.description,
        "associated_by": "given" if ms.associated else "realm.field.associate",
        "train_views": list(train_cams.names),
        "association": asdict(assoc),
        "train": asdict(train),
        "device": str(dev),
        "torch": torch.__version__,
    }
    t0 = time.perf_counter()
    quality = held_out_quality(field, scene, test_cams, root, backend=backend)
    t["quality"] = time.perf_counter() - t0
    field.provenance["timings_s"] = {k: round(v, 3) for k, v in t.items()}
    if quality is not None:
        field.provenance["quality"] = quality
    field.save(out)
    ckpt.unlink(missing_ok=True)
    if quality is not None:
        log(f"held-out best-match IoU: {quality['best_match_iou_mean']:.3f}")
        if "label_purity" in quality:
            log(f"per-Gaussian label purity: {quality['label_purity']:.3f}")
    return BuildReport(out, num_ids, len(id_maps), t, quality, field)
