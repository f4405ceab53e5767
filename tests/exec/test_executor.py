"""The executor layer and dataset runs in this process: error lines, dataset roots, bad scenes, resume."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from _exec_tiny import SCENE_NAMES, tiny_specs

from realm.errors import ConfigError, SceneFormatError
from realm.exec import (
    ExecConfig,
    InProcessExecutor,
    Task,
    is_dataset_root,
    make_executor,
    read_dataset_root,
    run_eval_dataset,
)


def _double(x: int, *, device: str) -> tuple[int, str]:
    if x < 0:
        raise ValueError(f"negative input {x}\nsecond line of the message")
    return 2 * x, device


def test_in_process_executor_reports_failures_as_one_line_and_goes_on():
    tasks = [Task("a", _double, (1,), device="cpu"), Task("b", _double, (-1,)), Task("c", _double, (3,))]
    outcomes = list(InProcessExecutor().map(tasks))
    assert [o.key for o in outcomes] == ["a", "b", "c"]
    assert outcomes[0].ok and outcomes[0].result == (2, "cpu") and outcomes[2].result == (6, "auto")
    assert not outcomes[1].ok and outcomes[1].result is None
    assert outcomes[1].error == "ValueError: negative input -1"  # one line, the exception's first
    assert all(o.wall_s >= 0 for o in outcomes)


def test_exec_config_checks_and_picks_in_process_by_default():
    assert isinstance(make_executor(ExecConfig()), InProcessExecutor)
    assert ExecConfig(ray=()).address is None and ExecConfig(ray=("auto",)).address == "auto"
    with pytest.raises(ConfigError, match="at most one ADDRESS"):
        ExecConfig(ray=("a:1", "b:2"))
    with pytest.raises(ConfigError, match="tasks_per_gpu=0"):
        ExecConfig(tasks_per_gpu=0)


def test_dataset_roots_folder_and_list_file(tiny_dataset, tmp_path):
    assert is_dataset_root(tiny_dataset) and not is_dataset_root(tiny_dataset / "scene_a")
    assert [s.name for s in read_dataset_root(tiny_dataset)] == list(SCENE_NAMES)
    listing = tmp_path / "scenes.txt"
    listing.write_text(
        f"# two of them, in this order\n{tiny_dataset / 'scene_c'}\n\n{tiny_dataset}/scene_a  # a\n"
    )
    assert is_dataset_root(listing)
    assert [(s.name, s.path) for s in read_dataset_root(listing)] == [
        ("scene_c", tiny_dataset / "scene_c"),
        ("scene_a", tiny_dataset / "scene_a"),
    ]
    listing.write_text(f"{os.path.relpath(tiny_dataset / 'scene_a', tmp_path)}\n")
    assert read_dataset_root(listing)[0].path.resolve() == (tiny_dataset / "scene_a").resolve()
    listing.write_text(f"{tiny_dataset / 'scene_a'}\nmissing_scene\n")
    with pytest.raises(SceneFormatError, match="line 2: scene folder 'missing_scene' does not exist"):
        read_dataset_root(listing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneFormatError, match="neither a folder of scenes nor a list file"):
        read_dataset_root(tmp_path / "nothing")


def test_serial_run_writes_scenes_fields_and_table(serial_run):
    out, run = serial_run
    assert [s.name for s in run.scenes] == list(SCENE_NAMES) and not run.failed
    for s in run.scenes:
        d = json.loads((out / "scenes" / s.name / "eval.json").read_text())
        assert d["fingerprint"]["mllm"] == "sim:p=0.3" and d["models"]["simulated"] is True
        assert len(d["queries"]) == s.summary["n_queries"] > 0
        assert {"field.json", "tensors.pt", "dataset_field.json"} <= {
            p.name for p in (out / "fields" / s.name).iterdir()
        }
    miou = [s.summary["miou"] for s in run.scenes]
    assert run.overall["miou"] == pytest.approx(sum(miou) / 3)
    table = (out / "dataset.md").read_text()
    assert "| method | scene_a mIoU | scene_a mBIoU | scene_b mIoU" in table
    assert f"**{100 * run.overall['miou']:.1f}**" in table


def test_bad_scene_fails_with_its_line_the_others_are_kept(serial_run, tiny_dataset, tmp_path):
    """A scene with broken annotations fails alone (one line in the table); done scenes are reused."""
    out, run = serial_run
    field, spec = tiny_specs()
    work = tmp_path / "out"
    shutil.copytree(out, work)
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset / "scene_b", broken)
    shutil.rmtree(broken / "test_mask")
    (broken / "split.json").unlink()
    no_ply = tmp_path / "no_ply"
    shutil.copytree(tiny_dataset / "scene_c", no_ply)
    (no_ply / "point_cloud.ply").write_bytes(b"not a ply")
    listing = tmp_path / "scenes.txt"
    listing.write_text(f"{tiny_dataset / 'scene_a'}\n{broken}\n{no_ply}\n")
    again = run_eval_dataset(
        listing, work, field_spec=field, spec=spec, device="cpu", backend="torch", log=lambda s: None
    )
    by = {s.name: s for s in again.scenes}
    assert by["scene_a"].status == "reused" and by["scene_a"].summary == run.scenes[0].summary
    assert by["broken"].status == "failed" and "\n" not in by["broken"].error
    assert "broken" in by["broken"].error and "layout" in by["broken"].error
    assert by["no_ply"].status == "failed" and "no 3DGS PLY" in by["no_ply"].error
    assert again.overall["miou"] == run.scenes[0].summary["miou"]
    table = (work / "dataset.md").read_text()
    assert "1 of 3 scenes" in table and f"| broken | failed: {by['broken'].error} |" in table
