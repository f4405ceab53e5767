"""The executor layer without any scene: error lines, executor choice, dataset roots."""

from __future__ import annotations

import os

import pytest
from _exec_tiny import SCENE_NAMES

from realm.errors import ConfigError, SceneFormatError
from realm.exec import (
    ExecConfig,
    InProcessExecutor,
    Task,
    is_dataset_root,
    make_executor,
    read_dataset_root,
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


def test_dataset_roots_folder_and_list_file(tmp_path):
    tiny_dataset = tmp_path / "dataset"
    for name in SCENE_NAMES:
        (tiny_dataset / name / "test_mask").mkdir(parents=True)  # enough to be taken for a scene
    (tiny_dataset / "notes").mkdir()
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
