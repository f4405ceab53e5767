"""Set queries (several targets, absent objects): the set rule, the agent, ``realm query`` / ``realm edit``
and the set-query evaluation on a tiny synthetic scene.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading the
scene's ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from realm.agent import SetConfig, set_vote, wants_many
from realm.cli import main
from realm.errors import ConfigError

FAST = ["--cfg.n-cluster", "8", "--cfg.render-max-side", "96", "--cfg.local-scale", "1", "--cfg.steps", "5"]
"""Query options that keep a CLI query short on the CPU."""


def test_set_rule_keeps_ids_voted_in_enough_of_the_views_that_show_them():
    cfg = SetConfig(vote_share=0.5, min_votes=2, verify_share=0.2, verify_candidates=2)
    votes = {1: 6, 2: 3, 3: 1, 4: 2, 5: 1}
    shown = {1: 8, 2: 4, 3: 1, 4: 8, 5: 10}
    v = set_vote(votes, shown, cfg)
    assert v.accepted == (1, 2)  # 6/8 and 3/4; most votes first
    # 3: share 1.0 but one vote (a stray box); 4: 2/8 = 0.25; 5: 0.1 is below verify_share
    assert v.undecided == (3, 4)
    assert v.share[4] == 0.25 and 5 not in v.undecided
    # an id voted in more views than its id map shows it counts as shown there
    assert set_vote({7: 3}, {7: 1}, cfg).share[7] == 1.0
    assert set_vote({}, {1: 5}, cfg).accepted == ()
    assert set_vote({1: 5, 2: 5, 3: 5}, {}, SetConfig(max_targets=2)).accepted == (1, 2)


def test_a_view_shows_an_id_only_from_a_share_of_its_pixels():
    from types import SimpleNamespace

    from realm.agent._set_query import _tally, shown_pixels

    def view(pixels: dict[int, int], named: tuple[int, ...] = ()) -> tuple[SimpleNamespace, np.ndarray]:
        m = np.zeros(100 * 100, np.int32)  # (H, W) = (100, 100): 0.5 % is 50 pixels
        start = 0
        for i, n in pixels.items():
            m[start : start + n] = i
            start += n
        boxes = [SimpleNamespace(target_id=i, score=0.9) for i in named]
        return SimpleNamespace(ids=set(named), boxes=boxes), m.reshape(100, 100)

    views = [view({5: 35, 6: 400}), view({5: 60, 6: 400}, named=(6,)), view({5: 20}, named=(5,))]
    answers, maps = [a for a, _ in views], [m for _, m in views]
    assert shown_pixels(maps[0], 30, 0.005) == 50 and shown_pixels(maps[0], 30, 0.0) == 30
    votes, _, shown = _tally(answers, maps, 30, 0.005)
    # id 5: 35 px (under 50: not shown), 60 px (shown), 20 px but named (shown)
    assert shown[5] == 2 and votes[5] == 1 and shown[6] == 2 and votes[6] == 1
    _, _, by_pixels = _tally(answers, maps, 30, 0.0)
    assert by_pixels[5] == 3  # the pixel count alone: 35 >= 30 counts


def test_set_config_and_modes_are_checked():
    for bad in (
        {"vote_share": 0.0},
        {"min_votes": 0},
        {"verify_views": -1},
        {"max_targets": 0},
        {"shown_share": 1.0},
        {"shown_share": -0.1},
    ):
        with pytest.raises(ConfigError):
            SetConfig(**bad)
    assert wants_many("all the mugs") and wants_many("the bowl and the spoon") and wants_many("Both cans")
    assert not wants_many("the red mug") and not wants_many("what would I drink coffee from?")


@pytest.fixture(scope="module")
def world(tiny_synth_world):
    from realm.sim import load_ground_truth

    root, scene, field = tiny_synth_world
    return root, scene, field, load_ground_truth(scene)


@pytest.fixture(scope="module")
def agent(world):
    from realm.agent import Agent, QueryConfig

    _, scene, field, _ = world
    cfg = QueryConfig(n_cluster=8, n_global=6, render_max_side=96, local_scale=1.0, n_closeups=1, steps=5)
    return Agent(
        scene,
        field,
        grounder="sim:p=0,malformed_rate=0",
        segmenter="sim",
        cfg=cfg,
        device="cpu",
        backend="torch",
    )


def _truth_of(world, agent, ids: list[int]) -> set[str]:
    """The ground-truth object names the field ids mostly carry."""
    gt = world[3]
    labels = agent.engine.labels.cpu().numpy()
    names = {i.id: i.name for i in gt.instances}
    return {names[int(np.bincount(gt.gaussian_ids[labels == i]).argmax())] for i in ids}


def _untimed(doc):
    """A result.json document without its wall-clock figures (timings, the accounting's seconds)."""
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if k != "timings_s" and not k.endswith("_s")}
    return [_untimed(v) for v in doc] if isinstance(doc, list) else doc


def _query_of(world, typ: str) -> dict:
    return next(q for q in world[3].set_queries if q["type"] == typ)


def test_lookalike_query_returns_both_objects(world, agent):
    q = _query_of(world, "lookalike")
    r = agent.query(q["text"], targets="many")
    assert r.found and not r.absent
    assert len(r.targets) == 2 and _truth_of(world, agent, [t.id for t in r.targets]) == set(q["targets"])
    union = np.zeros_like(r.mask3d)
    for t in r.targets:
        assert t.mask3d.any() and t.votes >= 2 and t.votes <= t.shown and t.label
        assert not (t.coarse_mask3d & ~(agent.engine.labels.cpu().numpy() == t.id)).any()
        union |= t.mask3d
    assert (r.mask3d == union).all() and r.target_id == r.targets[0].id
    doc = r.to_json()
    assert doc["answer"] == "2 target(s)" and [t["id"] for t in doc["targets"]] == [t.id for t in r.targets]
    assert all(t["mask_gaussians"] > 0 for t in doc["targets"])


def test_single_object_query_is_the_default_path_unchanged(world, agent):
    name = next(i.name for i in world[3].objects)
    text = world[3].prompts[name]["explicit"][0]
    base = agent.engine.run(text, agent.grounder, agent.segmenter)
    r = agent.query(text)
    assert type(r) is type(base) and (r.mask3d == base.mask3d).all()
    assert (r.route, r.route_reason) == ("mllm", "no concept segmenter configured")  # the router's note
    assert _untimed(r.to_json()) == {**_untimed(base.to_json()), "route_reason": r.route_reason}
    # the set path on a one-object sentence names the same object
    many = agent.query(text, targets="many")
    assert [t.id for t in many.targets] == [base.target_id]


def test_absent_query_says_not_found_and_exits_0_without_a_ply(world, capsys):
    root, scene, field, _ = world
    text = _query_of(world, "absent")["text"]
    out = root / "absent"
    args = ["query", str(scene), text, "--field", str(field), "--out", str(out), "--targets", "many"]
    args += ["--mllm", "sim:p=0.3,absent_answer_rate=0.1", *FAST]
    assert main(args) == 0
    said = capsys.readouterr().out
    assert said.startswith("not found: ")
    assert not (out / "object.ply").exists() and not (out / "target_masks.npy").exists()
    r = json.loads((out / "result.json").read_text())
    assert r["found"] is False and r["absent"] is True and r["answer"] == "not found"
    assert r["explanation"] and r["message"] == f"not found: {r['explanation']}" and r["targets"] == []
    assert not np.load(out / "mask3d.npy").any()


def test_query_and_edit_take_every_target(world, capsys):
    root, scene, field, _ = world
    q = _query_of(world, "category")
    out = root / "cat"
    base = ["--field", str(field), "--mllm", "sim:p=0,malformed_rate=0", "--targets", "many"]
    assert main(["query", str(scene), q["text"], *base, *FAST, "--out", str(out)]) == 0
    assert "2 target(s)" in capsys.readouterr().out
    tm = np.load(out / "target_masks.npy")
    r = json.loads((out / "result.json").read_text())
    assert tm.shape[0] == len(r["targets"]) == 2 and (tm.any(0) == np.load(out / "mask3d.npy")).all()
    # realm edit's query mode (``--targets many``): the edit's target is every object's mask
    from realm.agent import QueryConfig
    from realm.edit import resolve_target

    fast = QueryConfig(n_cluster=8, render_max_side=96, local_scale=1.0, steps=5)
    tgt = resolve_target(
        scene,
        query=q["text"],
        field=field,
        mllm="sim:p=0,malformed_rate=0",
        sam="sim",
        query_options={"device": "cpu", "backend": "torch", "cfg": fast},
        targets="many",
    )
    assert tgt.source["targets_mode"] == "many" and len(tgt.source["target_ids"]) == 2
    assert set(tgt.source["target_ids"]) == {t["id"] for t in r["targets"]}
    assert (tgt.mask.numpy() == np.load(out / "mask3d.npy")).all()


def test_set_query_evaluation_scores_union_and_absent(world, agent):
    from realm.eval import read_dataset
    from realm.eval._runner import evaluate_set_queries

    queries = [_query_of(world, "lookalike"), _query_of(world, "absent")]
    run = evaluate_set_queries(agent, read_dataset(world[1]), queries)
    t = run.table
    assert t.n_present == 1 and t.n_absent == 1 and t.absent_accuracy == 1.0
    assert t.precision == 1.0 and t.recall == 1.0 and t.miou > 0.7
    assert "Set queries" in run.to_markdown() and run.to_dict()["queries"][1]["said_absent"] is True
