"""Dataset runs of three tiny synthetic scenes: in this process (tables, a bad scene, resume, the CLI),
then on a local two-process Ray cluster (head + one worker node, 127.0.0.1 only, started and torn down
here): the Ray run equals the in-process run query by query; a worker killed mid-run loses its scene
only, and a rerun completes it without redoing the others; the accuracy suite's Ray path equals its
in-process numbers. The Ray tests skip when ray is not installed.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading ground
truth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import pytest
from _exec_tiny import SCENE_NAMES, tiny_specs, write_tiny_dataset

from realm.exec import run_eval_dataset

LOOPBACK = "127.0.0.1"


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("exec_dataset"))


@pytest.fixture(scope="module")
def serial_run(tiny_dataset, tmp_path_factory):
    """The dataset evaluated in this process, one scene after another: (out folder, DatasetRun)."""
    from realm.exec import InProcessExecutor

    field, spec = tiny_specs()
    out = tmp_path_factory.mktemp("exec_serial")
    run = run_eval_dataset(
        tiny_dataset,
        out,
        field_spec=field,
        spec=spec,
        executor=InProcessExecutor(),
        device="cpu",
        backend="torch",
        log=lambda s: None,
    )
    return out, run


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
    assert by["no_ply"].status == "failed" and "point_cloud.ply: not a PLY file" in by["no_ply"].error
    assert again.overall["miou"] == run.scenes[0].summary["miou"]
    table = (work / "dataset.md").read_text()
    assert "1 of 3 scenes" in table and f"| broken | failed: {by['broken'].error} |" in table


FIELD_ARGS = ["--masks", "sim:seed=0", "--lift.max-side", "64", "--device", "cpu"]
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


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster of two nodes (one CPU each) on 127.0.0.1; its address. Ray's loopback-only mode
    (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps every address 127.0.0.1) and a short temp dir (socket
    paths) are set before ray is imported and put back at the end."""
    saved = {
        k: os.environ.get(k)
        for k in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_TMPDIR", "RAY_USAGE_STATS_ENABLED")
    }
    tmp = tempfile.mkdtemp(prefix="rt", dir="/tmp")
    os.environ.update(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_TMPDIR=tmp, RAY_USAGE_STATS_ENABLED="0")
    try:
        pytest.importorskip("ray")
        from ray.cluster_utils import Cluster

        # token authentication off: every port of this throwaway cluster is bound to 127.0.0.1
        c = Cluster(
            initialize_head=True,
            head_node_args={"num_cpus": 1, "node_ip_address": LOOPBACK, "include_dashboard": False},
            enable_token_auth=False,
        )
        try:
            c.add_node(num_cpus=1, node_ip_address=LOOPBACK)
            c.wait_for_nodes()
            yield c.address
        finally:
            c.shutdown()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(tmp, ignore_errors=True)


def _descends_from_me(pid: int) -> bool:
    me = os.getpid()
    while pid > 1:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        pid = int(stat.rsplit(")", 1)[1].split()[1])  # the parent's pid
        if pid == me:
            return True
    return False


def _kill_task_worker(task_name: str, timeout_s: float, killed: list[int]) -> None:
    """SIGKILL the Ray worker process (of this test's cluster) running the task named ``task_name``, as
    soon as it runs (Ray titles it ``ray::<task name>``)."""
    title = f"ray::{task_name}".encode()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not killed:
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(title) and _descends_from_me(int(entry)):
                os.kill(int(entry), signal.SIGKILL)
                killed.append(int(entry))
                return
        time.sleep(0.05)


def _queries(out: Path, name: str) -> list[tuple]:
    d = json.loads((out / "scenes" / name / "eval.json").read_text())
    return [
        (q["query"], q["found"], q["target_id"], q["miou"], q["mbiou"], q["coarse_miou"])
        for q in d["queries"]
    ]


def _table_rows(out: Path) -> list[str]:
    """The dataset table's method row and its per-scene rows without the status column."""
    lines = (out / "dataset.md").read_text().splitlines()
    method = [ln for ln in lines if ln.startswith("| realm |")]
    scenes = [
        ln.split(" | ", 2)[0] + " | " + ln.split(" | ", 2)[2] for ln in lines if ln.startswith("| scene_")
    ]
    return method + scenes


def test_dataset_on_ray_equals_serial_and_survives_a_killed_worker(
    cluster, serial_run, tiny_dataset, tmp_path
):
    from realm.exec import RayExecutor, run_eval_dataset

    serial_out, serial = serial_run
    field, spec = tiny_specs()
    out = tmp_path / "ray_out"

    def run(log):
        with RayExecutor(cluster) as ex:
            assert ex.name.startswith("ray (2 nodes, 2 CPUs")
            return run_eval_dataset(
                tiny_dataset,
                out,
                field_spec=field,
                spec=spec,
                executor=ex,
                device="cpu",
                backend="torch",
                log=log,
            )

    killed: list[int] = []
    killer = threading.Thread(target=_kill_task_worker, args=("realm:scene_b", 120.0, killed), daemon=True)
    killer.start()
    lines: list[str] = []
    first = run(lines.append)
    killer.join()
    assert killed, "the worker running scene_b was never seen"
    by = {s.name: s for s in first.scenes}
    assert by["scene_a"].status == by["scene_c"].status == "done"
    assert by["scene_b"].status == "failed" and by["scene_b"].error.startswith("Ray task lost: ")
    assert "\n" not in by["scene_b"].error and any(
        ln.startswith("scene scene_b: FAILED: Ray task lost") for ln in lines
    )
    assert not (out / "scenes" / "scene_b").exists() and not (out / "fields" / "scene_b").exists()
    for name in ("scene_a", "scene_c"):
        assert _queries(out, name) == _queries(serial_out, name)
    assert f"| scene_b | failed: {by['scene_b'].error} |" in (out / "dataset.md").read_text()

    mtimes = {n: (out / "scenes" / n / "eval.json").stat().st_mtime_ns for n in ("scene_a", "scene_c")}
    second = run(lambda s: None)
    assert [s.status for s in second.scenes] == ["reused", "done", "reused"]
    assert {n: (out / "scenes" / n / "eval.json").stat().st_mtime_ns for n in mtimes} == mtimes
    for name in SCENE_NAMES:
        assert _queries(out, name) == _queries(serial_out, name)
    assert second.overall == serial.overall
    assert _table_rows(out) == _table_rows(serial_out) and len(_table_rows(out)) == 4


def test_accuracy_suite_on_ray_equals_in_process(cluster, tmp_path):
    """One tiny suite scene, in process and as a Ray task (scene and field reused, runs recomputed)."""
    from realm.agent._config import QueryConfig
    from realm.bench import AccuracyConfig, run_accuracy
    from realm.exec import RayExecutor

    cfg = AccuracyConfig(
        scenes=("easy",),
        preset="small",
        train_views=8,
        test_views=1,
        error_rates=(0.3,),
        baseline=False,
        ablations=(),
        n_cluster_sweep=(),
        n_global_sweep=(),
        steps_sweep=(),
        kinds=("explicit",),
        field_max_side=64,
        query=QueryConfig(
            steps=5, n_cluster=4, n_global=2, fallback_views=1, max_local_views=2, n_closeups=1
        ),
    )
    here = run_accuracy(cfg, tmp_path / "here", device="cpu", backend="torch", progress=False)
    for sub in ("scenes", "fields"):
        shutil.copytree(tmp_path / "here" / sub, tmp_path / "ray" / sub)
    with RayExecutor(cluster) as ex:
        there = run_accuracy(
            cfg, tmp_path / "ray", device="cpu", backend="torch", progress=False, executor=ex
        )
    assert there.reused_runs == [] and there.scenes["easy"].reused_field
    assert there.executor.startswith("ray") and there.timings_s["workers"] > 0
    assert set(there.runs) == set(here.runs) == {"p=0.3"}
    for key, run in here.runs.items():
        mine, theirs = run.scenes["easy"], there.runs[key].scenes["easy"]
        assert mine.n_queries > 0
        for a, b in zip(mine.queries, theirs.queries, strict=True):
            assert {k: v for k, v in a.items() if k != "timings"} == {
                k: v for k, v in b.items() if k != "timings"
            }
        assert (there.runs[key].miou, there.runs[key].mbiou) == (run.miou, run.mbiou)
    assert "scene tasks that ran on ray" in (tmp_path / "ray" / "report.md").read_text()
    assert dataclasses.asdict(here.scenes["easy"])["num_objects"] == there.scenes["easy"].num_objects
