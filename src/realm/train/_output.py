"""The trained scene folder, in the INRIA / gsplat output layout, so that it is itself a scene path::

    OUT/
      cameras.json                              # every camera (train and held-out), INRIA format
      cfg_args                                  # INRIA Namespace: where the images are
      cfg.json                                  # the TrainConfig and the capture it was trained from
      point_cloud/iteration_<N>/point_cloud.ply # the Gaussians after N steps (each eval step and the last)
      images/                                   # only when the capture was undistorted: the images trained on
      train.json                                # PSNR/SSIM per held-out view and their means, timings
      test_views.png                            # contact sheet: render | photo per held-out view
      ckpts/ckpt.pt                             # the latest checkpoint (removed when training ends)

Each file is written atomically and each ``iteration_<N>`` folder is filled beside its place and renamed
into it, so an interrupted run leaves no half-written PLY.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from realm._util import atomic_path, write_json_atomic
from realm.scene import Cameras, GaussianScene, write_inria_cameras, write_ply
from realm.train._config import TrainConfig
from realm.train._data import Capture

IMAGES = "images"
"""Folder of the undistorted images inside the output (resampled captures only)."""


def write_static(out: Path, capture: Capture, cfg: TrainConfig) -> None:
    """cameras.json, cfg_args, cfg.json and (resampled captures) the undistorted images."""
    out.mkdir(parents=True, exist_ok=True)
    if capture.resampled:
        from PIL import Image

        for name, img in zip(capture.cameras.names, capture.images, strict=True):
            dst = out / IMAGES / (Path(name).stem + ".png")
            if not dst.is_file():
                with atomic_path(dst) as tmp:
                    Image.fromarray(img.numpy()).save(tmp, format="PNG")
        source, images = ".", IMAGES
    else:
        folder = capture.images_dir or capture.root / IMAGES
        source, images = str(folder.resolve().parent), folder.name
    write_inria_cameras(
        out / "cameras.json", capture.cameras if capture.resampled else _at_image_size(capture.cameras)
    )
    args = f"Namespace(images={images!r}, model_path='.', resolution={cfg.data_factor}, "
    args += f"sh_degree={cfg.sh_degree}, source_path={source!r}, white_background=False)"
    with atomic_path(out / "cfg_args") as tmp:
        tmp.write_text(args)
    write_json_atomic(
        out / "cfg.json",
        {
            "trainer": "realm train",
            "source": str(capture.root.resolve()),
            "config": cfg.to_json(),
            "num_train_views": len(capture.train),
            "num_test_views": len(capture.test),
            "test_views": [capture.cameras.names[i] for i in capture.test],
            "notes": list(capture.notes),
        },
    )


def _at_image_size(cams: Cameras) -> Cameras:
    """The cameras rescaled to the size of the (referenced, original) image files they name: a capture
    trained at a ``data_factor`` keeps its photos, so its cameras.json must describe them at full size."""
    from realm._limits import image_size

    sizes = [image_size(p) if p is not None and Path(p).is_file() else None for p in cams.image_paths]
    if not cams.image_paths or any(s is None for s in sizes):
        return cams
    w = np.array([s[0] for s in sizes], dtype=cams.width.dtype)  # type: ignore[index]
    h = np.array([s[1] for s in sizes], dtype=cams.height.dtype)  # type: ignore[index]
    return cams.resized_to(w, h)


def write_iteration(out: Path, step: int, scene: GaussianScene) -> Path:
    """``point_cloud/iteration_<step>/point_cloud.ply``, written in a temporary folder and renamed."""
    parent = out / "point_cloud"
    parent.mkdir(parents=True, exist_ok=True)
    final = parent / f"iteration_{step}"
    tmp = Path(tempfile.mkdtemp(prefix=f".iteration_{step}.", suffix=".tmp", dir=parent))
    try:
        write_ply(tmp / "point_cloud.ply", scene, layout="inria")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final / "point_cloud.ply"


def write_contact_sheet(path: Path, rows: list[tuple[np.ndarray, np.ndarray]], tile_width: int) -> None:
    """A PNG with one row per view: render | photo, each (H, W, 3) uint8, scaled to ``tile_width``."""
    from PIL import Image

    if not rows:
        return
    tiles: list[list[Image.Image]] = []
    for render, photo in rows:
        h, w = render.shape[:2]
        th = max(1, round(h * tile_width / w))
        pair = [
            Image.fromarray(a).resize((tile_width, th), Image.Resampling.LANCZOS) for a in (render, photo)
        ]
        tiles.append(pair)
    height = sum(p[0].height for p in tiles)
    sheet = Image.new("RGB", (2 * tile_width, height))
    y = 0
    for left, right in tiles:
        sheet.paste(left, (0, y))
        sheet.paste(right, (tile_width, y))
        y += left.height
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")


def write_report(out: Path, report: dict[str, Any]) -> None:
    write_json_atomic(out / "train.json", report)
