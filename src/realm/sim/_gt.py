"""Ground truth of a synthetic scene: instance records, rendered instance-id maps, and the loader.

Files (all in the scene folder, see docs/SYNTH.md):

* ``instances.json``: list of :class:`Instance` records.
* ``gaussian_ids.npy``: (N,) int32 instance id of every Gaussian of ``point_cloud.ply`` (same order).
* ``split.json``: ``{"train": [image names], "test": [image names]}``.
* ``gt_ids/<image stem>.png``: uint16 PNG (H, W) instance id per pixel, 0 = nothing there. An id map is
  rendered from one-hot instance features: pixel = 1 + argmax_k of the alpha-blended one-hot vector
  where the accumulated opacity exceeds ``gt_alpha_threshold`` (see ``synth.json``), else 0.
* ``test_mask/<image stem>/<object name>.png``: per test view, 0/255 uint8 mask ``gt_ids == id`` of
  every queryable object (kind "object") with at least ``min_mask_pixels`` pixels in that view.
* ``prompts.json``: object name -> ``{"explicit": [...], "implicit": [...]}``.
* ``queries.json`` (optional; scenes written before it have none): ``{"format_version": 1, "queries":
  [{"text", "kind", "type", "targets", "category"}, ...]}``, queries about zero, one or several objects
  (``realm.sim._prompts.make_set_queries``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from realm._io import view_stem
from realm.errors import SceneFormatError
from realm.scene import Cameras, GaussianScene

QUERYABLE_KIND = "object"
"""Instances of this kind are the queryable objects (others are "furniture" and "room")."""


@dataclass(frozen=True)
class Instance:
    """One ground-truth instance (an object, a piece of furniture or a room surface)."""

    id: int
    """instance id >= 1 (0 means "nothing")"""
    name: str
    """unique name, e.g. "red_mug", "table", "wall_north\""""
    category: str
    """catalogue category, e.g. "mug", "table", "wall\""""
    kind: str
    """"object" (queryable), "furniture" or "room\""""
    color: tuple[float, float, float]
    """main colour, RGB in [0, 1]"""
    num_gaussians: int
    bbox_min: tuple[float, float, float]
    """axis-aligned bounds of its Gaussian means (metres)"""
    bbox_max: tuple[float, float, float]
    center: tuple[float, float, float]
    """centre of the bounds (metres)"""
    color_name: str | None = None
    """palette name of ``color`` for objects ("red"), else None"""
    support: str | None = None
    """what an object stands on: "table" or "floor" (None for others)"""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> Instance:
        return Instance(
            id=int(d["id"]),
            name=str(d["name"]),
            category=str(d["category"]),
            kind=str(d["kind"]),
            color=tuple(float(c) for c in d["color"]),
            num_gaussians=int(d["num_gaussians"]),
            bbox_min=tuple(float(c) for c in d["bbox_min"]),
            bbox_max=tuple(float(c) for c in d["bbox_max"]),
            center=tuple(float(c) for c in d["center"]),
            color_name=d.get("color_name"),
            support=d.get("support"),
        )


# ------------------------------------------------------------------------------------------ id maps
def one_hot(ids: torch.Tensor, num_instances: int) -> torch.Tensor:
    """(N,) ids in 1..K -> (N, K) float32 one-hot features (column k is instance k + 1)."""
    return torch.nn.functional.one_hot(ids.long() - 1, num_instances).to(torch.float32)


def id_map_from_features(features: torch.Tensor, alpha: torch.Tensor, threshold: float) -> torch.Tensor:
    """(..., K) blended one-hot features and (..., 1) alpha -> (...) int64 ids (0 where alpha <= threshold)."""
    ids = features.argmax(-1) + 1
    return torch.where(alpha[..., 0] > threshold, ids, torch.zeros_like(ids))


def render_views(
    scene: GaussianScene,
    cameras: Cameras,
    *,
    num_instances: int,
    alpha_threshold: float,
    background: tuple[float, float, float],
    batch: int,
    backend: str,
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Render every camera: yields (camera index, RGB (H, W, 3) uint8, ids (H, W) uint16).

    ``scene.attributes["instance_id"]`` holds the ids; colour and one-hot features come from one pass.
    """
    from realm.render import render

    feats = one_hot(scene.attributes["instance_id"], num_instances).to(scene.device)
    bg = torch.tensor(background, dtype=torch.float32, device=scene.device)
    for start in range(0, len(cameras), batch):
        idx = list(range(start, min(start + batch, len(cameras))))
        with torch.no_grad():
            out = render(scene, cameras[idx], features=feats, backgrounds=bg, depth="none", backend=backend)
        ids = id_map_from_features(out.features, out.alpha, alpha_threshold).cpu().numpy().astype(np.uint16)
        rgb = (out.colors.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        for j, i in enumerate(idx):
            yield i, rgb[j], ids[j]


def read_id_png(path: Path) -> np.ndarray:
    """(H, W) uint16 ids of a ``gt_ids`` PNG."""
    if not path.is_file():
        raise SceneFormatError(path, "no such id map")
    with Image.open(path) as im:
        if im.mode not in ("I;16", "I", "L"):
            raise SceneFormatError(path, f"id map has PNG mode {im.mode}, expected 16-bit grey")
        return np.asarray(im).astype(np.uint16)


# ------------------------------------------------------------------------------------------ loader
def _json(path: Path) -> Any:
    if not path.is_file():
        raise SceneFormatError(path, "missing (not a realm synth scene folder?)")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise SceneFormatError(path, f"invalid JSON: {e.msg} at line {e.lineno}") from None


@dataclass(frozen=True)
class GroundTruth:
    """The ground truth of a scene folder written by :func:`realm.sim.write_scene`."""

    root: Path
    instances: list[Instance]
    gaussian_ids: np.ndarray
    """(N,) int32 instance id per Gaussian of ``point_cloud.ply``"""
    split: dict[str, list[str]]
    """"train" / "test" -> image names (``frame_00000.png``)"""
    prompts: dict[str, dict[str, list[str]]]
    """object name -> {"explicit": [...], "implicit": [...]}"""
    config: dict[str, Any]
    """the generator's settings (``synth.json``)"""
    set_queries: list[dict[str, Any]] = field(default_factory=list)
    """queries about zero, one or several objects (``queries.json``; empty when the file is absent)"""

    @property
    def objects(self) -> list[Instance]:
        """The queryable instances (kind "object")."""
        return [i for i in self.instances if i.kind == QUERYABLE_KIND]

    def instance(self, key: str | int) -> Instance:
        """Look an instance up by name or id."""
        for inst in self.instances:
            if inst.name == key or inst.id == key:
                return inst
        raise KeyError(f"{self.root}: no instance {key!r}")

    def id_map(self, view: str) -> np.ndarray:
        """(H, W) uint16 instance ids of ``view`` (image name, with or without ``.png``)."""
        return read_id_png(self.root / "gt_ids" / f"{view_stem(view)}.png")

    def test_masks(self, view: str) -> dict[str, np.ndarray]:
        """object name -> (H, W) bool mask for a test view, from ``test_mask/<view>/``."""
        folder = self.root / "test_mask" / view_stem(view)
        if not folder.is_dir():
            raise SceneFormatError(folder, "no test masks for this view")
        out = {}
        for p in sorted(folder.glob("*.png")):
            with Image.open(p) as im:
                out[p.stem] = np.asarray(im.convert("L")) > 127
        return out


def load_ground_truth(root: str | Path) -> GroundTruth:
    """Read the ground truth of a scene folder (see the module notes for the files)."""
    root = Path(root)
    if not root.is_dir():
        raise SceneFormatError(root, "no such scene folder")
    instances = [Instance.from_json(d) for d in _json(root / "instances.json")]
    ids_path = root / "gaussian_ids.npy"
    if not ids_path.is_file():
        raise SceneFormatError(ids_path, "missing")
    gaussian_ids = np.load(ids_path)
    if gaussian_ids.ndim != 1 or gaussian_ids.dtype.kind not in "iu":
        raise SceneFormatError(
            ids_path, f"expected (N,) integer ids, got {gaussian_ids.dtype} {gaussian_ids.shape}"
        )
    known = {i.id for i in instances}
    stray = set(np.unique(gaussian_ids).tolist()) - known - {0}  # 0 = none (a trained-like floater)
    if stray:
        raise SceneFormatError(ids_path, f"ids {sorted(stray)[:5]} are not in instances.json")
    split = _json(root / "split.json")
    if not isinstance(split, dict) or not {"train", "test"} <= set(split):
        raise SceneFormatError(root / "split.json", 'expected {"train": [...], "test": [...]}')
    return GroundTruth(
        root=root,
        instances=instances,
        gaussian_ids=gaussian_ids.astype(np.int32),
        split={k: list(v) for k, v in split.items()},
        prompts=_json(root / "prompts.json"),
        config=_json(root / "synth.json") if (root / "synth.json").is_file() else {},
        set_queries=_set_queries(root / "queries.json"),
    )


def _set_queries(path: Path) -> list[dict[str, Any]]:
    """The queries of ``queries.json`` ([] when absent); SceneFormatError when malformed."""
    if not path.is_file():
        return []
    data = _json(path)
    queries = data.get("queries") if isinstance(data, dict) else None
    if not isinstance(queries, list) or not all(
        isinstance(q, dict) and isinstance(q.get("text"), str) and isinstance(q.get("targets"), list)
        for q in queries
    ):
        raise SceneFormatError(path, 'expected {"queries": [{"text": ..., "targets": [...]}, ...]}')
    return queries
