"""The trained track: a synthetic scene's rendered images and cameras trained into a 3DGS (``realm train``),
with the synthetic scene's exact ground truth beside it.

:func:`write_trained_track` turns a scene folder written by :func:`realm.sim.write_scene` into::

    OUT/
      cameras.json, cfg_args, cfg.json, train.json, point_cloud/iteration_<N>/   # realm train's output
      instances.json, prompts.json, split.json, synth.json, queries.json  # the source scene's ground truth
      images/, gt_ids/, test_mask/        # the photos, per-view ground truth of the same cameras (2D test masks)
      gaussian_ids.npy                    # (N,) per trained Gaussian: the id of the nearest source Gaussian
      gt_source/point_cloud.ply, gt_source/gaussian_ids.npy   # the source surfel scene and its ids

It is an ordinary scene path (``realm field build``, ``realm query``, ``realm eval``,
``realm bench accuracy``). The test masks are the source scene's 2D files; the SIMULATED models'
ground-truth id maps for any camera (global views, close-ups) are rendered from ``gt_source/``
(:func:`realm.sim.ground_truth_oracle`), the layout of :func:`realm.sim.write_trainlike_scene` too.
``gaussian_ids.npy`` (nearest source Gaussian) serves only what needs a per-Gaussian label of the trained
scene (the 3D IoU of a query, matching field ids to instances).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from realm.errors import ConfigError
from realm.sim._trainlike import GT_SOURCE

if TYPE_CHECKING:
    from realm.train import TrainConfig

GROUND_TRUTH_FILES = ("instances.json", "prompts.json", "split.json", "synth.json")
"""Files of the synthetic scene's ground truth copied beside the trained scene."""
OPTIONAL_FILES = ("queries.json",)
"""Copied when the source scene has them."""
GROUND_TRUTH_DIRS = ("images", "gt_ids", "test_mask")
"""Folders of per-view data (same cameras, so valid for the trained scene), copied: the photos the 3DGS
was trained on and scored against (an evaluation dataset's ``images/``), the per-view ground truth."""


def trained_track_config(
    steps: int, *, data_factor: int = 1, seed: int = 0, cap_max: int = 8_000
):  # -> realm.train.TrainConfig
    """A short schedule for synthetic captures (``realm demo``, the benchmark's trained track on the
    CPU): the simple_trainer schedule compressed to ``steps``, SH degree 1, at most ``cap_max``
    Gaussians, images downscaled by ``data_factor``."""
    from realm.train import TrainConfig

    return TrainConfig(
        steps=steps,
        eval_steps=(),
        checkpoint_every=0,
        seed=seed,
        data_factor=data_factor,
        sh_degree=1,
        sh_degree_interval=max(1, steps // 3),
        refine_start=max(1, steps // 10),
        refine_every=max(1, steps // 10),
        refine_stop=max(2, (steps * 3) // 4),
        reset_every=10 * steps,
        cap_max=cap_max,
        log_every=max(1, steps // 50),
    )


def transfer_ground_truth(source: Path, trained: Path) -> None:
    """Give the trained scene folder ``trained`` the ground truth of the synthetic scene ``source``:
    the files and per-view folders copied, the source Gaussians and ids in ``gt_source/``, and
    ``gaussian_ids.npy`` with each trained Gaussian's nearest source Gaussian's id."""
    from scipy.spatial import cKDTree

    from realm._util import save_npy_atomic
    from realm.scene import load_scene, read_ply, write_inria_cameras

    for name in GROUND_TRUTH_FILES:
        shutil.copyfile(source / name, trained / name)
    for name in OPTIONAL_FILES:
        if (source / name).is_file():
            shutil.copyfile(source / name, trained / name)
    for name in GROUND_TRUTH_DIRS:
        if (source / name).is_dir():
            shutil.copytree(source / name, trained / name, dirs_exist_ok=True)
    (trained / GT_SOURCE).mkdir(exist_ok=True)
    shutil.copyfile(source / "point_cloud.ply", trained / GT_SOURCE / "point_cloud.ply")
    shutil.copyfile(source / "gaussian_ids.npy", trained / GT_SOURCE / "gaussian_ids.npy")
    # the source's cameras at full resolution (training may have downscaled them): the test masks and
    # ground-truth maps are of those cameras
    write_inria_cameras(trained / "cameras.json", load_scene(source).cameras)
    means = read_ply(source / "point_cloud.ply").means.numpy()
    ids = np.load(source / "gaussian_ids.npy")
    gaussians = load_scene(trained).gaussians
    if gaussians is None:
        raise ConfigError(f"{trained}: no trained PLY")
    _, nearest = cKDTree(means).query(gaussians.means.numpy(), k=1)
    save_npy_atomic(trained / "gaussian_ids.npy", ids[nearest].astype(np.int32))


def write_trained_track(
    scene_dir: str | Path,
    out: str | Path,
    train_cfg: TrainConfig | None = None,
    *,
    device: str = "auto",
    overwrite: bool = False,
    progress: bool = False,
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """Train a 3DGS on the images and cameras of the synthetic scene folder ``scene_dir`` (its
    ``split.json`` train views; ``realm train``) and write the trained-track scene ``out`` (module
    docstring) with ``scene_dir``'s ground truth. ``train_cfg`` None: :func:`trained_track_config` (500
    steps). Returns ``realm train``'s report. Atomic: ``out`` appears complete or not at all."""
    from realm.train import train_scene

    src, out = Path(scene_dir), Path(out)
    for name in ("point_cloud.ply", "gaussian_ids.npy", *GROUND_TRUTH_FILES):
        if not (src / name).is_file():
            raise ConfigError(f"{src}: not a synthetic scene folder (no {name})")
    if out.exists() and not overwrite:
        raise ConfigError(f"{out} already exists (pass overwrite=True to replace it)")
    cfg = train_cfg if train_cfg is not None else trained_track_config(500)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        report = train_scene(
            src, tmp / "scene", config=cfg, device=device, overwrite=True, progress=progress, log=log
        )
        transfer_ground_truth(src, tmp / "scene")
        if out.exists():
            shutil.rmtree(out)
        (tmp / "scene").rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return report
