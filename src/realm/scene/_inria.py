"""The output folder of the original 3DGS training code (INRIA) and of trainers that copy its layout.

::

    output/<run>/
      cfg_args                      # Namespace(... source_path='/data/x', images='images', ...)
      cameras.json                  # [{id, img_name, width, height, position, rotation, fy, fx}, ...]
      input.ply                     # the SfM points it started from
      point_cloud/iteration_7000/point_cloud.ply
      point_cloud/iteration_30000/point_cloud.ply

``cameras.json`` holds OpenCV camera-to-world poses: ``rotation`` is the 3x3 camera-to-world rotation
(row by row) and ``position`` the camera centre; ``fx``/``fy`` are in pixels of ``width`` x ``height``
(the training resolution); the principal point is the image centre (the INRIA code assumes it).
``img_name`` is the image file name without its extension.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from realm._limits import check_rotation
from realm._util import write_json_atomic
from realm.errors import SceneFormatError
from realm.scene._cameras import Cameras
from realm.scene._transforms import read_json

_ITERATION = re.compile(r"iteration_(\d+)$")
_GSPLAT_PLY = re.compile(r"point_cloud_(\d+)\.ply$")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG", ".tif", ".tiff", ".webp", ".bmp")


def find_iteration_ply(root: str | Path) -> Path | None:
    """The PLY of the highest training iteration under ``root``: INRIA's
    ``point_cloud/iteration_<N>/point_cloud.ply`` or gsplat's ``ply/point_cloud_<N>.ply``; None if none."""
    root = Path(root)
    found: list[tuple[int, Path]] = []
    if (root / "point_cloud").is_dir():
        for d in (root / "point_cloud").iterdir():
            m = _ITERATION.match(d.name)
            if m and (d / "point_cloud.ply").is_file():
                found.append((int(m.group(1)), d / "point_cloud.ply"))
    if not found and (root / "ply").is_dir():
        for f in (root / "ply").iterdir():
            m = _GSPLAT_PLY.match(f.name)
            if m and f.is_file():
                found.append((int(m.group(1)), f))
    return max(found)[1] if found else None


def iteration_output_root(ply: str | Path) -> Path | None:
    """For ``<root>/point_cloud/iteration_<N>/point_cloud.ply`` (or gsplat's ``<root>/ply/point_cloud_<N>.ply``),
    the output root; else None."""
    ply = Path(ply)
    if _ITERATION.match(ply.parent.name) and ply.parent.parent.name == "point_cloud":
        return ply.parent.parent.parent
    if _GSPLAT_PLY.match(ply.name) and ply.parent.name == "ply":
        return ply.parent.parent
    return None


def source_images_dir(root: str | Path) -> Path | None:
    """The training images folder named by an INRIA ``cfg_args`` (``source_path`` / ``images``), if it exists."""
    cfg = Path(root) / "cfg_args"
    if not cfg.is_file():
        return None
    text = cfg.read_text(encoding="utf-8", errors="replace")
    src = re.search(r"source_path=(['\"])(.*?)\1", text)
    images = re.search(r"images=(['\"])(.*?)\1", text)
    if src is None:
        return None
    d = Path(src.group(2)) / (images.group(2) if images else "images")
    if not d.is_absolute():
        d = Path(root) / d
    return d if d.is_dir() else None


def _images_by_stem(images_dir: Path | None) -> dict[str, Path]:
    if images_dir is None or not images_dir.is_dir():
        return {}
    out: dict[str, Path] = {}
    for f in sorted(images_dir.iterdir()):
        if f.suffix in IMAGE_SUFFIXES:
            out.setdefault(f.stem, f)
    return out


def read_inria_cameras(path: str | Path, *, images_dir: str | Path | None = None) -> Cameras:
    """Read an INRIA ``cameras.json``; ``image_paths`` are looked up by ``img_name`` in ``images_dir``."""
    path = Path(path)
    entries = read_json(path)
    if not isinstance(entries, list):
        raise SceneFormatError(path, "not an INRIA cameras.json: expected a list of cameras")
    keys = ("img_name", "width", "height", "position", "rotation", "fx", "fy")
    images = _images_by_stem(Path(images_dir) if images_dir is not None else None)
    w2c, paths, names = [], [], []
    for i, e in enumerate(entries):
        missing = [k for k in keys if not isinstance(e, dict) or k not in e]
        if missing:
            raise SceneFormatError(path, f"camera {i}: missing {' '.join(missing)}")
        c2w = np.eye(4)
        c2w[:3, :3] = np.asarray(e["rotation"], np.float64).reshape(3, 3)
        c2w[:3, 3] = np.asarray(e["position"], np.float64).reshape(3)
        check_rotation(path, c2w[:3, :3], f"camera {i}")
        w2c.append(np.linalg.inv(c2w))
        name = str(e["img_name"])
        names.append(name)
        found = images.get(name)  # older INRIA code stores the stem, newer the file name
        if found is None and images_dir is not None and (Path(images_dir) / name).is_file():
            found = Path(images_dir) / name
        paths.append(
            found if found is not None else (Path(images_dir) / name if images_dir is not None else None)
        )
    width = np.array([int(e["width"]) for e in entries])
    height = np.array([int(e["height"]) for e in entries])
    return Cameras(
        world_to_cam=np.array(w2c).reshape(-1, 4, 4),
        fx=[float(e["fx"]) for e in entries],
        fy=[float(e["fy"]) for e in entries],
        cx=width / 2.0,
        cy=height / 2.0,
        width=width,
        height=height,
        distortion=[{"model": "PINHOLE"} for _ in entries],
        image_paths=paths,
        names=names,
    )


def write_inria_cameras(path: str | Path, cameras: Cameras) -> None:
    """Write ``cameras`` as an INRIA ``cameras.json`` (atomically; the principal point is not stored)."""
    c2w = cameras.cam_to_world
    entries: list[dict[str, Any]] = []
    for i in range(len(cameras)):
        entries.append(
            {
                "id": i,
                "img_name": Path(cameras.names[i]).stem,
                "width": int(cameras.width[i]),
                "height": int(cameras.height[i]),
                "position": c2w[i, :3, 3].tolist(),
                "rotation": c2w[i, :3, :3].tolist(),
                "fy": float(cameras.fy[i]),
                "fx": float(cameras.fx[i]),
            }
        )
    write_json_atomic(path, entries)
