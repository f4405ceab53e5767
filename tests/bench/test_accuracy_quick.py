"""The accuracy benchmark end to end: the quick suite, halved in size, through the Python API.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading ground
truth. At p = 0 the simulated grounder always names the queried object when it is visible, so the full
method must pick the right object for every query whose object the identity field has an id for.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from realm.agent._route import is_noun_phrase
from realm.bench import AccuracyConfig, prepare_scene, run_accuracy, synth_config
from realm.bench._accuracy import (
    CachedOracle,
    _field_matches,
    _field_record,
    _run_path,
    _scene_matches,
    load_saved_run,
    run_fingerprint,
)
from realm.sim._scene_gen import SMALL_CATEGORIES

TINY = dataclasses.replace(AccuracyConfig.quick(), train_views=24, test_views=3)
"""The quick suite (one 8-object scene, p in {0, 0.3}, three ablations) with half its field training and
half its training and test views (the small preset's 48 and 6)."""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return out, run_accuracy(TINY, out, device="cpu", progress=False)


def _unit(v) -> bool:
    return isinstance(v, float) and math.isfinite(v) and 0.0 <= v <= 1.0


def test_outputs_exist_and_say_simulated(bench):
    out, _ = bench
    for name in ("report.md", "results.json", "accuracy_vs_error.png", "stage_times.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "accuracy_vs_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "SIMULATED" in report and "docs/SIMULATED_MODELS.md" in report
    assert "![mIoU vs error rate](accuracy_vs_error.png)" in report
    assert "![time per stage](stage_times.png)" in report
    d = json.loads((out / "results.json").read_text())
    assert d["simulated_models"] is True and d["environment"]["torch"]
    assert d["timings_s"]["total"] > 0
    assert (out / "scenes" / "standard" / "synth.json").is_file()
    assert (out / "fields" / "standard" / "field.json").is_file()


def test_tables_finite_in_unit_range(bench):
    _, res = bench
    main = {(r.method, r.p) for r in res.plan.main}
    assert main == {("full", 0.0), ("single-view", 0.0), ("full", 0.3), ("single-view", 0.3)}
    for run in res.runs.values():
        for v in (run.miou, run.mbiou, run.coarse_miou, run.coarse_mbiou, run.right_object_rate):
            assert _unit(v), (run.key, v)
        scene = run.scenes["standard"]
        assert scene.n_queries == len(scene.queries) > 0
        for o in scene.objects:
            assert _unit(o["miou"]) and _unit(o["mbiou"]), o
        assert run.timing_means_s["total"] > 0
    report = (bench[0] / "report.md").read_text()
    for title in ("REALM (full)", "single-view baseline"):
        assert title in report


def test_ablation_rows_exist(bench):
    out, res = bench
    rows = {r.method: r for r in res.plan.ablations}
    assert set(rows) == {"full", "no-global", "no-local", "random-views"}
    assert all(r.p == 0.3 for r in rows.values())
    assert res.runs[rows["no-local"].run].overrides == {"use_local": False}
    assert res.runs[rows["random-views"].run].overrides == {"view_sampling": "random"}
    # without the local stage the refined mask is the coarse one
    nl = res.runs[rows["no-local"].run]
    assert nl.miou == pytest.approx(nl.coarse_miou)
    report = (out / "report.md").read_text()
    for title in ("w/o global stage", "w/o local stage", "random views instead of K-means"):
        assert title in report


def test_route_table_shows_the_mllm_and_the_routed_path_side_by_side(bench):
    out, res = bench
    rows = {r.method: r for r in res.plan.routes}
    assert set(rows) == {"mllm", "routed"} and all(r.p == 0.3 for r in rows.values())
    mllm, routed = res.runs[rows["mllm"].run], res.runs[rows["routed"].run]
    assert rows["mllm"].run == next(r.run for r in res.plan.main if r.method == "full" and r.p == 0.3)
    mq, rq = mllm.scenes["standard"].queries, routed.scenes["standard"].queries
    assert [q["query"] for q in mq] == [q["query"] for q in rq]  # the same explicit queries
    assert all(q["route"] == "mllm" and q["mllm_calls"] > 0 and q["mllm_rounds"] >= 1 for q in mq)
    for q in rq:  # noun phrases on the concept path (no MLLM call), the rest ("the plant in the red pot") not
        assert q["route"] == ("concept" if is_noun_phrase(q["query"]) else "mllm"), q["query"]
        assert (q["mllm_calls"] == 0 and q["mllm_rounds"] == 0) == (q["route"] == "concept"), q
        assert q["sam_calls"] > 0
    n_concept = sum(q["route"] == "concept" for q in rq)
    assert n_concept >= len(rq) - 2 and _unit(routed.miou) and _unit(routed.right_object_rate)
    report = (out / "report.md").read_text()
    assert "## Query routes side by side" in report and "routed (noun phrases: concept segmenter)" in report
    assert f"| {100 * n_concept / len(rq):.1f}% |" in report
    doc = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in doc["route_table"]] == ["mllm", "routed"]


def test_p0_full_method_finds_every_resolvable_object(bench):
    out, res = bench
    full = res.runs[next(r.run for r in res.plan.main if r.method == "full" and r.p == 0.0)]
    queries = full.scenes["standard"].queries
    category = {
        i["name"]: i["category"] for i in json.loads((out / "scenes/standard/instances.json").read_text())
    }
    # only objects a few cm across (a few dozen pixels at 160x120, which the simulated masks drop as
    # fragments) may lack an identity-field id; the agent cannot pick an id the field does not have
    missing = [q["object"] for q in queries if not q["object_in_field"]]
    assert all(category[o] in SMALL_CATEGORIES for o in missing), missing
    resolvable = [q for q in queries if q["object_in_field"]]
    assert len(resolvable) >= 5, missing
    for q in resolvable:
        assert q["found"] and q["right_object"], q
        assert q["miou"] >= 0.3, q
    assert sum(q["miou"] for q in resolvable) / len(resolvable) >= 0.7
    assert full.right_object_rate == pytest.approx(len(resolvable) / len(queries))


def test_reuses_scene_field_and_runs(bench):
    out, res = bench
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "fields/standard").iterdir()}
    info = prepare_scene("standard", TINY, out, device="cpu", log=lambda s: None)
    assert info.reused_scene and info.reused_field
    assert {p: p.stat().st_mtime_ns for p in (out / "fields/standard").iterdir()} == mtimes
    # another lifting resolution is another field
    other = dataclasses.replace(TINY, field_max_side=TINY.field_max_side + 1)
    assert not _field_matches(out / "fields/standard", _field_record(out / "scenes/standard", other))
    assert _scene_matches(out / "scenes/standard", synth_config("standard", other))
    assert not _scene_matches(
        out / "scenes/standard", synth_config("standard", dataclasses.replace(TINY, seed=1))
    )
    # a second call loads every run from OUT/runs/ instead of querying again
    again = run_accuracy(TINY, out, device="cpu", progress=False, write=False)
    assert len(again.reused_runs) == len(res.runs)
    for key, run in res.runs.items():
        assert again.runs[key].miou == run.miou
        assert again.runs[key].scenes["standard"].queries == run.scenes["standard"].queries
    # another error model is another run
    spec = res.plan.runs[0]
    info = res.scenes["standard"]
    record = _field_record(out / "scenes/standard", TINY)
    fp = run_fingerprint(TINY, spec, info, record, res.environment["git_commit"])
    path = _run_path(out, "standard", spec.key)
    assert load_saved_run(path, fp) is not None
    assert load_saved_run(path, {**fp, "p": 0.5}) is None


def test_cached_oracle_returns_the_oracles_maps(bench):
    import torch

    from realm.agent import GroundTruthOracle
    from realm.scene import load_scene
    from realm.sim import load_ground_truth

    out, _ = bench
    root = out / "scenes/standard"
    scene = load_scene(root).gaussians
    oracle = GroundTruthOracle(scene, torch.as_tensor(load_ground_truth(root).gaussian_ids))
    cams = load_scene(root).cameras
    cached = CachedOracle(oracle, max_views=3)
    first = cached.id_maps(cams[[0, 1, 2]])
    again = cached.id_maps(cams[[2, 0, 5]])  # two hits, one miss; the cache keeps the 3 latest
    assert (cached.hits, cached.misses) == (2, 4)
    assert np.array_equal(again, oracle.id_maps(cams[[2, 0, 5]]))
    assert np.array_equal(first, oracle.id_maps(cams[[0, 1, 2]]))
    assert again.dtype == np.int32 and len(cached._maps) == 3
    assert cached.gaussian_ids is oracle.gaussian_ids


def test_a_lost_scene_task_is_named_and_the_others_are_kept(bench, tmp_path):
    """The suite runs each scene as one executor task: a scene whose task is lost (here made to fail
    on purpose) is named in a one-line error after the others ran; their runs stay saved for a rerun."""
    import shutil

    from realm.errors import RealmError
    from realm.exec import InProcessExecutor, TaskOutcome
    from realm.exec._executor import run_task

    class LosesEasy(InProcessExecutor):
        def map(self, tasks):
            for t in tasks:
                lost = TaskOutcome(t.key, error="Ray task lost: WorkerCrashedError: the worker died")
                yield lost if t.key == "easy" else run_task(t, t.device)

    out, res = bench
    shutil.copytree(out, tmp_path / "out")
    cfg = dataclasses.replace(TINY, scenes=("standard", "easy"))
    with pytest.raises(RealmError, match=r"1 of 2 scenes failed \(easy: Ray task lost: WorkerCrashedError"):
        run_accuracy(cfg, tmp_path / "out", device="cpu", progress=False, executor=LosesEasy())
    assert not (tmp_path / "out" / "runs" / "easy").exists()
    again = run_accuracy(
        dataclasses.replace(cfg, scenes=("standard",)), tmp_path / "out", device="cpu", progress=False
    )
    assert len(again.reused_runs) == len(res.runs) and again.executor == "in-process"
