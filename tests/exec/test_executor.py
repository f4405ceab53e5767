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


FIELD_ARGS = ["--masks", "sim:seed=0", "--train.steps", "20", "--train.max-side", "64", "--device", "cpu"]
EVAL_ARGS = ["--mllm", "sim:p=0.3", "--kind", "explicit", "--cfg.steps", "5", "--cfg.n-cluster", "4"]
EVAL_ARGS += [
    "--cfg.n-global",
    "2",
    "--cfg.fallback-views",
    "1",
    "--cfg.max-local-views",
    "2",
    "--cfg.n-closeups",
    "1",
]


def test_cli_over_a_dataset_root_resumes_and_rebuilds_what_is_missing(
    serial_run, tiny_dataset, tmp_path, capsys
):
    """``realm field build DATASET`` keeps current fields (those eval built too) and builds a missing one
    the same way; ``realm eval DATASET`` with nothing left to do reuses every scene."""
    import torch

    from realm.cli import main

    out, run = serial_run
    work = tmp_path / "out"
    shutil.copytree(out, work)
    shutil.rmtree(work / "fields" / "scene_b")
    args = ["field", "build", str(tiny_dataset), "--out", str(work / "fields"), "--backend", "torch"]
    assert main(args + FIELD_ARGS) == 0
    said = capsys.readouterr().out
    assert "scene_a: reused" in said and "scene_b: done" in said and "scene_c: reused" in said
    rebuilt = torch.load(work / "fields/scene_b/tensors.pt")
    before = torch.load(out / "fields/scene_b/tensors.pt")
    assert rebuilt.keys() == before.keys() and all(torch.equal(rebuilt[k], before[k]) for k in before)
    assert json.loads((work / "fields/fields.json").read_text())["scenes"][1]["summary"]["num_ids"] > 0

    args = ["eval", str(tiny_dataset), "--out", str(work), "--backend", "torch"]
    assert main(args + FIELD_ARGS + EVAL_ARGS) == 0
    said = capsys.readouterr()
    assert said.err.count("reusing the saved result") == 3
    assert f"mIoU {100 * run.overall['miou']:.2f}" in said.out
    assert main(["eval", str(tiny_dataset / "scene_a"), "--out", str(tmp_path / "x")]) == 1
    assert "--field FOLDER is needed" in capsys.readouterr().err
