"""Set queries over a dataset root: ``realm eval DATASET --set-queries`` runs each scene's queries.json
(several objects, absent objects) in the scene's task, writes the scores into the scene's eval.json /
eval.md, and averages them over the scenes in dataset.json / dataset.md; the numbers equal the
single-scene path's (realm.eval.evaluate_set_queries on the same field).

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading ground
truth. The tiny scenes are far too small for good numbers; the tests compare numbers between paths.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
from _exec_tiny import SCENE_NAMES, tiny_specs, write_tiny_dataset
from test_dataset import EVAL_ARGS, FIELD_ARGS

from realm.exec import run_eval_dataset

SCENES = SCENE_NAMES[:2]
N_PRESENT, N_ABSENT = 2, 2
"""Set queries kept per scene (the first present and the first absent ones of its queries.json)."""


@pytest.fixture(scope="module")
def set_run(tmp_path_factory):
    """Two tiny scenes, each with a shortened queries.json, evaluated with set queries: (list file,
    out folder, spec, DatasetRun)."""
    root = write_tiny_dataset(tmp_path_factory.mktemp("sets_dataset"), len(SCENES))
    for name in SCENES:
        path = root / name / "queries.json"
        d = json.loads(path.read_text())
        present = [q for q in d["queries"] if q["targets"]][:N_PRESENT]
        absent = [q for q in d["queries"] if not q["targets"]][:N_ABSENT]
        assert len(present) == N_PRESENT and len(absent) == N_ABSENT
        path.write_text(json.dumps({**d, "queries": present + absent}))
    listing = root / "scenes.txt"
    listing.write_text("".join(f"{n}\n" for n in SCENES))
    field, spec = tiny_specs()
    spec = dataclasses.replace(spec, set_queries=True)
    out = tmp_path_factory.mktemp("sets_out")
    kw = {"field_spec": field, "spec": spec, "device": "cpu", "backend": "torch", "log": lambda s: None}
    return listing, out, kw, run_eval_dataset(listing, out, **kw)


def test_each_scene_scores_its_set_queries_and_the_table_averages_them(set_run):
    listing, out, _, run = set_run
    assert [s.name for s in run.scenes] == list(SCENES) and not run.failed
    for s in run.scenes:
        d = json.loads((out / "scenes" / s.name / "eval.json").read_text())
        sq = d["set_queries"]
        assert (sq["n_present"], sq["n_absent"]) == (N_PRESENT, N_ABSENT)
        assert [bool(r["targets"]) for r in sq["queries"]] == [True] * N_PRESENT + [False] * N_ABSENT
        assert s.summary["set_miou"] == sq["miou"] and s.summary["set_recall"] == sq["recall"]
        assert s.summary["set_absent_accuracy"] == sq["absent_accuracy"]
        assert 0.0 <= sq["miou"] <= 1.0 and 0.0 <= sq["precision"] <= 1.0
        assert "## Set queries" in (out / "scenes" / s.name / "eval.md").read_text()
        assert d["fingerprint"]["set_queries"]["queries_sha256"]
    for key in ("set_miou", "set_precision", "set_recall", "set_absent_accuracy"):
        assert run.overall[key] == pytest.approx(sum(s.summary[key] for s in run.scenes) / len(SCENES))
    table = (out / "dataset.md").read_text()
    assert "Set queries (several objects; absent objects):" in table
    a = run.scenes[0].summary
    assert f"| scene_a | {N_PRESENT} | {100 * a['set_miou']:.1f} |" in table
    assert f"| **mean** | | **{100 * run.overall['set_miou']:.1f}** |" in table
    assert (
        json.loads((out / "dataset.json").read_text())["overall"]["set_recall"] == run.overall["set_recall"]
    )


def test_dataset_set_scores_equal_the_single_scene_path_and_a_rerun_reuses_them(set_run):
    from realm.agent import Agent
    from realm.eval._datasets import read_dataset
    from realm.eval._runner import evaluate_set_queries
    from realm.sim import read_ground_truth, segmenter_for

    listing, out, kw, run = set_run
    spec = kw["spec"]
    scene = listing.parent / "scene_b"
    agent = Agent(
        scene,
        out / "fields" / "scene_b",
        grounder=spec.mllm,
        segmenter=segmenter_for(spec.mllm, spec.sam),
        cfg=spec.query_config(),
        device="cpu",
        backend="torch",
    )
    single = evaluate_set_queries(
        agent, read_dataset(scene), read_ground_truth(scene).set_queries, cfg=spec.query_config()
    )
    saved = json.loads((out / "scenes" / "scene_b" / "eval.json").read_text())["set_queries"]["queries"]
    keys = ("query", "targets", "said_absent", "ids", "union_iou", "per_target_iou", "precision", "recall")
    assert [{k: r[k] for k in keys} for r in single.records] == [{k: r[k] for k in keys} for r in saved]

    again = run_eval_dataset(listing, out, **kw)
    assert [s.status for s in again.scenes] == ["reused"] * len(SCENES)
    assert again.overall == run.overall


def test_plain_and_set_runs_have_different_fingerprints(set_run):
    from realm.exec._dataset import DatasetScene, _eval_fingerprint, field_fingerprint

    listing, _, kw, _ = set_run
    scene = DatasetScene("scene_a", listing.parent / "scene_a")
    fp = field_fingerprint(scene.path, kw["field_spec"])
    plain = dataclasses.replace(kw["spec"], set_queries=False)
    assert "set_queries" not in _eval_fingerprint(scene, fp, plain)
    assert _eval_fingerprint(scene, fp, kw["spec"]) != _eval_fingerprint(scene, fp, plain)
    stricter = dataclasses.replace(kw["spec"], sets=dataclasses.replace(kw["spec"].set_config(), min_votes=3))
    assert _eval_fingerprint(scene, fp, stricter) != _eval_fingerprint(scene, fp, kw["spec"])


def test_cli_dataset_root_accepts_set_queries(set_run, capsys):
    """``realm eval DATASET --set-queries`` with everything done reuses every scene and prints the means."""
    from realm.cli import main

    listing, out, _, run = set_run
    args = ["eval", str(listing), "--out", str(out), "--backend", "torch", "--set-queries"]
    assert main(args + FIELD_ARGS + EVAL_ARGS) == 0
    said = capsys.readouterr()
    assert said.err.count("reusing the saved result") == len(SCENES)
    assert f"set queries: mIoU (union) {100 * run.overall['set_miou']:.2f}" in said.out
