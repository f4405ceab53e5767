"""``realm train`` on the CPU: a tiny capture trains, a resumed run repeats an uninterrupted one bitwise,
the output is a scene path, and bad captures end in one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from realm.cli import main
from realm.scene import load_scene, read_ply
from realm.train import TrainConfig, train_scene

TINY = TrainConfig(
    steps=150,
    eval_steps=(),
    checkpoint_every=0,
    sh_degree=1,
    sh_degree_interval=50,
    refine_start=30,
    refine_every=30,
    refine_stop=120,
    reset_every=10_000,
    cap_max=2_500,
    log_every=50,
)
"""Schedules scaled down to a 150-step run on 10 views of 64x48."""


def test_tiny_capture_trains_on_the_cpu(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    report = train_scene(tiny_capture, out, config=TINY, device="cpu", progress=False, log=lambda s: None)
    # a flat grey guess scores ~12 dB on these views; 150 steps of 600 SfM points reach > 20 dB
    assert report["psnr"] > 20.0, report["psnr"]
    assert 0.5 < report["ssim"] <= 1.0
    assert report["num_test_views"] == 3 and len(report["evaluations"][-1]["views"]) == 3
    assert 600 < report["num_gaussians"] <= TINY.cap_max  # the densifier grew it, within the cap
    saved = json.loads((out / "train.json").read_text())
    assert saved["psnr"] == report["psnr"] and saved["complete"]
    assert (out / "test_views.png").is_file() and not (out / "ckpts").exists()
    # the output is a scene path: INRIA layout, cameras of every view, the original images referenced
    scene = load_scene(out)
    assert scene.format == "inria-output" and len(scene.cameras) == 13
    assert scene.gaussians is not None and scene.gaussians.num_gaussians == report["num_gaussians"]
    assert scene.images_dir is not None and scene.images_dir.resolve() == (tiny_capture / "images").resolve()
    assert not (out / "images").exists()


def test_resume_repeats_an_uninterrupted_run(tiny_capture: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(
        steps=40,
        eval_steps=(),
        checkpoint_every=20,
        sh_degree=1,
        sh_degree_interval=15,
        refine_start=5,
        refine_every=10,
        refine_stop=35,
        reset_every=25,
        cap_max=1_500,
        sheet_views=1,
    )
    quiet = {"device": "cpu", "progress": False, "log": lambda s: None}
    train_scene(tiny_capture, tmp_path / "a", config=cfg, **quiet)

    def interrupt(done: int) -> None:
        if done == 30:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_scene(tiny_capture, tmp_path / "b", config=cfg, on_step=interrupt, **quiet)
    b = tmp_path / "b"
    assert (b / "ckpts" / "ckpt.pt").is_file()
    assert not list((b / "point_cloud").glob("*")) if (b / "point_cloud").exists() else True
    assert not [p for p in b.rglob("*") if p.name.startswith(".")]  # no temporary leftovers
    train_scene(
        tiny_capture, b, config=TrainConfig(steps=1), resume=True, **quiet
    )  # config from the checkpoint
    ga = read_ply(tmp_path / "a" / "point_cloud" / "iteration_40" / "point_cloud.ply")
    gb = read_ply(b / "point_cloud" / "iteration_40" / "point_cloud.ply")
    assert ga.num_gaussians == gb.num_gaussians
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(ga, name), getattr(gb, name)), name


def _copy(capture: Path, dst: Path) -> Path:
    shutil.copytree(capture, dst)
    return dst


def _cli_error(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("realm train: error: "), err
    return err


def test_bad_captures_end_in_one_line_errors(
    tiny_capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from realm.scene import read_colmap, write_colmap

    none = _copy(tiny_capture, tmp_path / "none")
    for f in (none / "images").iterdir():
        f.unlink()
    err = _cli_error(["train", str(none), "--out", str(tmp_path / "o1"), "--device", "cpu"], capsys)
    assert "none of the 13 images" in err

    some = _copy(tiny_capture, tmp_path / "some")
    for f in sorted((some / "images").iterdir())[:2]:
        f.unlink()
    err = _cli_error(["train", str(some), "--out", str(tmp_path / "o2"), "--device", "cpu"], capsys)
    assert "2 of 13 images are missing" in err

    fov = _copy(tiny_capture, tmp_path / "fov")
    model = read_colmap(fov / "sparse" / "0")
    cams = model.to_cameras(fov / "images")
    cams.distortion = [{"model": "FOV", "omega": 0.1} for _ in range(len(cams))]
    write_colmap(fov / "sparse" / "0", cams, points=model.points)
    err = _cli_error(["train", str(fov), "--out", str(tmp_path / "o3"), "--device", "cpu"], capsys)
    assert "distortion model 'FOV' cannot be undistorted" in err
    assert not (tmp_path / "o3").exists() or not any((tmp_path / "o3").iterdir())


def test_output_folder_is_not_clobbered(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    err = _cli_error(
        ["train", str(tiny_capture), "--out", str(out), "--device", "cpu", "--overwrite"], capsys
    )
    assert "not a realm train output" in err and (out / "keep.txt").is_file()
    err = _cli_error(["train", str(tiny_capture), "--out", str(out), "--device", "cpu", "--resume"], capsys)
    assert "nothing to resume" in err


@pytest.mark.parametrize("name", ["fox", "cup_colmap"])
def test_real_captures_load_and_take_a_few_steps(name: str, data_dir: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(steps=3, eval_steps=(), data_factor=16, init_num_points=500, sh_degree=0, sheet_views=2)
    report = train_scene(
        data_dir / name, tmp_path / name, config=cfg, device="cpu", progress=False, log=lambda s: None
    )
    assert np.isfinite(report["psnr"]) and report["num_test_views"] >= 9
    scene = load_scene(tmp_path / name)
    assert (
        scene.format == "inria-output"
        and len(scene.cameras) == report["num_train_views"] + report["num_test_views"]
    )
    if name == "fox":  # OPENCV k1 k2 p1 p2 + Windows paths: undistorted copies are carried, centred pinhole
        assert len(list((tmp_path / name / "images").glob("*.png"))) == len(scene.cameras)
        assert np.allclose(scene.cameras.cx, scene.cameras.width / 2)
        assert scene.images_dir == tmp_path / name / "images"
    else:  # SIMPLE_PINHOLE, centred: the original images are referenced
        assert scene.images_dir.resolve() == (data_dir / name / "images").resolve()
