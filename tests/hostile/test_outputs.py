"""Whole output sets: a re-run into the same --out leaves only its own files, an interrupted or failing
run leaves the earlier complete set, and outputs get the umask's normal mode."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from _broken import N_GAUSSIANS, write_base
from _cli import run_cli

from realm._util import OUTPUT_MANIFEST, output_set, write_json_atomic
from realm.errors import ConfigError


def snapshot(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def no_staging_left(parent: Path) -> bool:
    return not [
        p for p in parent.iterdir() if p.name.startswith(".") and (".new-" in p.name or ".old-" in p.name)
    ]


# ------------------------------------------------------------------------------------------ the helper
def test_a_rerun_replaces_the_whole_set(tmp_path):
    out = tmp_path / "out"
    with output_set(out) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "b.txt").write_text("1")
    with output_set(out) as tmp:
        (tmp / "c.txt").write_text("2")
    assert sorted(snapshot(out)) == [OUTPUT_MANIFEST, "c.txt"]
    assert json.loads((out / OUTPUT_MANIFEST).read_text())["files"] == ["c.txt"]
    assert no_staging_left(tmp_path)


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_an_interrupted_run_keeps_the_earlier_set(tmp_path, exc):
    out = tmp_path / "out"
    with output_set(out) as tmp:
        (tmp / "a.txt").write_text("old")
    before = snapshot(out)
    with pytest.raises(exc):
        with output_set(out) as tmp:
            (tmp / "a.txt").write_text("new")
            raise exc()
    assert snapshot(out) == before and no_staging_left(tmp_path)


def test_an_interrupt_between_the_two_renames_puts_the_old_set_back(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with output_set(out) as tmp:
        (tmp / "a.txt").write_text("old")
    before = snapshot(out)
    real, calls = os.replace, []

    def flaky(a, b):
        calls.append((a, b))
        if Path(a).name.startswith(".out.new-"):
            raise KeyboardInterrupt
        return real(a, b)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(KeyboardInterrupt):
        with output_set(out) as tmp:
            (tmp / "a.txt").write_text("new")
    monkeypatch.setattr(os, "replace", real)
    assert snapshot(out) == before and no_staging_left(tmp_path)


def test_a_folder_realm_did_not_write_is_never_replaced(tmp_path):
    (tmp_path / "mine.txt").write_text("precious")
    with pytest.raises(ConfigError, match="holds files realm did not write"):
        with output_set(tmp_path):
            pass
    assert (tmp_path / "mine.txt").read_text() == "precious"


def test_outputs_get_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        write_json_atomic(tmp_path / "x.json", {"v": float("nan")})
        with output_set(tmp_path / "set") as tmp:
            (tmp / "f").write_text("")
    finally:
        os.umask(old)
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "set").stat().st_mode & 0o777 == 0o750
    assert json.loads((tmp_path / "x.json").read_text()) == {"v": None}  # standard JSON, no NaN


# ------------------------------------------------------------------------------------------------ edit
def _mask(tmp_path: Path, name: str, keep: slice) -> Path:
    m = np.zeros(N_GAUSSIANS, bool)
    m[keep] = True
    np.save(tmp_path / name, m)
    return tmp_path / name


def test_edit_remove_everything_then_rerun_and_interrupt(tmp_path, monkeypatch):
    from realm.scene import read_ply

    scene = write_base(tmp_path / "scene")
    out = tmp_path / "out"
    common = ["--views", "1", "--resolution", "16", "--backend", "torch", "--device", "cpu", "--out", out]
    ran = run_cli(["edit", "remove", scene, "--mask", _mask(tmp_path, "all.npy", slice(None)), *common])
    assert ran.rc == 0, ran.err
    assert read_ply(out / "edited.ply").num_gaussians == 0  # zero-Gaussian PLYs are written and read
    ran = run_cli(["edit", "remove", scene, "--mask", _mask(tmp_path, "few.npy", slice(0, 5)), *common])
    assert ran.rc == 0, ran.err
    assert read_ply(out / "edited.ply").num_gaussians == N_GAUSSIANS - 5
    before = snapshot(out)

    import realm.edit._write as w

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(w, "png_bytes", interrupted)
    ran = run_cli(["edit", "remove", scene, "--mask", _mask(tmp_path, "all.npy", slice(None)), *common])
    assert ran.rc == 130 and "Traceback" not in ran.err
    assert snapshot(out) == before and no_staging_left(tmp_path)


# ------------------------------------------------------------------------------- query and field build
@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from realm.field import LiftConfig
    from realm.field._build import build_field
    from realm.sim import SynthConfig, generate_scene, write_scene

    root = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig.preset(
        "small", seed=1, num_objects=2, num_train_views=4, num_test_views=1, width=48, height=36
    )
    write_scene(generate_scene(cfg), root / "scene", device="cpu", render_backend="torch", progress=False)
    build_field(
        root / "scene",
        "sim:seed=0",
        root / "field",
        lift=LiftConfig(max_side=48),
        device="cpu",
        backend="torch",
        progress=False,
        log=lambda s: None,
    )
    prompts = json.loads((root / "scene" / "prompts.json").read_text())
    return root, next(iter(prompts.values()))["explicit"][0]


def test_query_rerun_and_interrupt_leave_whole_sets(synth, monkeypatch):
    import dataclasses

    from realm.agent import Agent
    from realm.agent._output import write_query_outputs

    root, sentence = synth
    out = root / "q"
    # a found result (its mask: the first ids' Gaussians) written by the real engine, as `realm query` does
    s = Agent(
        root / "scene", root / "field", grounder="sim:p=0", segmenter="sim", device="cpu", backend="torch"
    )
    r = s.query(sentence)
    mask = np.zeros(s.engine.scene.num_gaussians, bool)
    mask[: len(mask) // 3] = True
    write_query_outputs(s.engine, dataclasses.replace(r, found=True, target_id=1, mask3d=mask), out)
    assert {"object.ply", "overlays.png", "mask3d.npy", "result.json"} <= set(snapshot(out))
    base = [
        "--field",
        root / "field",
        "--mllm",
        "sim:p=0",
        "--out",
        out,
        "--device",
        "cpu",
        "--backend",
        "torch",
    ]
    ran = run_cli(["query", root / "scene", "the grand piano", *base])
    assert ran.rc == 0, ran.err
    assert "not found: not found" not in ran.out and "not found" in ran.out
    assert set(snapshot(out)) == {"mask3d.npy", "result.json", OUTPUT_MANIFEST}  # nothing of the found run
    before = snapshot(out)

    import realm.agent._output as o

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(o, "save_npy_atomic", interrupted)
    ran = run_cli(["query", root / "scene", sentence, *base])
    assert ran.rc == 130 and "Traceback" not in ran.err
    assert snapshot(out) == before and no_staging_left(root)


def test_an_interrupted_field_build_leaves_the_old_field(synth, monkeypatch):
    root, _ = synth
    out = root / "field"
    before = snapshot(out)
    args = ["field", "build", root / "scene", "--out", out, "--device", "cpu", "--backend", "torch"]
    args += ["--lift.max-side", "48"]

    import realm.field._build as b

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(b, "held_out_quality", interrupted)
    ran = run_cli(args)
    assert ran.rc == 130 and snapshot(out) == before and no_staging_left(root)
    monkeypatch.undo()
    ran = run_cli(args)
    assert ran.rc == 0, ran.err
    assert (out / "field.json").is_file() and no_staging_left(root)
