"""The query router and the concept path: explicit noun phrases answered by a concept segmenter with no MLLM
call, sentences that need reasoning by the MLLM; the rule, the override and the accounting.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading the
scene's ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from realm.agent._route import choose_route, is_noun_phrase
from realm.cli import main
from realm.errors import ConfigError

FAST = ["--cfg.n-cluster", "8", "--cfg.render-max-side", "96", "--cfg.local-scale", "1", "--cfg.steps", "5"]
"""Query options that keep a CLI query short on the CPU."""


@pytest.fixture(scope="module")
def world(tiny_synth_world):
    """(root, scene, field, ground truth, agent): the agent's segmenter answers concept prompts (exactly)."""
    from realm.agent import Agent, QueryConfig
    from realm.sim import load_ground_truth

    root, scene, field = tiny_synth_world
    fast = QueryConfig(n_cluster=8, n_global=6, render_max_side=96, local_scale=1.0, n_closeups=1, steps=5)
    exact = "sim-concept:miss_rate=0,false_positive_rate=0"
    sim = "sim:p=0,malformed_rate=0"
    agent = Agent(scene, field, grounder=sim, segmenter=exact, cfg=fast, device="cpu", backend="torch")
    return root, scene, field, load_ground_truth(scene), agent


@pytest.fixture(scope="module")
def agent(world):
    return world[4]


@pytest.mark.parametrize(
    "text",
    [
        "the red mug",
        "All the chairs",
        "the red mug and the blue mug",
        "mugs, books",
        "a small dark-green ball",
    ],
)
def test_noun_phrases(text):
    assert is_noun_phrase(text)


@pytest.mark.parametrize(
    "text",
    [
        "what would I drink my morning coffee from?",
        "something to hold a hot cup of tea",
        "the red cup for hot drinks",
        "the cup for hot drinks closest to the book",
        "the mug on the floor",
        "find the mug",
        "can you see a mug",
        "the mug that is red",
        "the big red shiny round ceramic coffee mug",
        "",
        "the mug and",
    ],
)
def test_sentences_that_need_reasoning(text):
    assert not is_noun_phrase(text)


def test_every_prompt_of_the_synthetic_scene_is_routed_by_kind(world):
    """The scene's explicit single-word-colour prompts are noun phrases; no implicit prompt is one."""
    gt = world[3]
    for p in gt.prompts.values():
        assert is_noun_phrase(p["explicit"][0]), p["explicit"][0]
        assert not any(is_noun_phrase(t) for t in p["implicit"]), p["implicit"]


def test_choose_route_rule_and_overrides(agent):
    seg = agent.segmenter
    assert choose_route("the red mug", "auto", seg) == ("concept", "an explicit noun phrase")
    assert choose_route("what holds tea?", "auto", seg)[0] == "mllm"
    assert choose_route("the red mug", "auto", None) == ("mllm", "no concept segmenter configured")
    assert choose_route("all the mugs", "auto", seg, many=True) == (
        "concept",
        "an explicit noun phrase (several targets)",
    )
    assert choose_route("the red mug", "mllm", seg)[0] == "mllm"
    assert choose_route("what holds tea?", "concept", seg)[0] == "concept"
    with pytest.raises(ConfigError, match="needs a concept segmenter"):
        choose_route("the red mug", "concept", object())
    with pytest.raises(ConfigError, match="route 'fast'"):
        choose_route("the red mug", "fast", seg)


def _truth(world, agent, target_id: int) -> str:
    gt = world[3]
    labels = agent.engine.labels.cpu().numpy()
    names = {i.id: i.name for i in gt.instances}
    return names[int(np.bincount(gt.gaussian_ids[labels == target_id]).argmax())]


def test_explicit_query_takes_the_concept_path_with_no_mllm_call(world, agent):
    gt = world[3]
    for obj in gt.objects[:2]:  # two of the four objects (each has a look-alike in the scene)
        text = gt.prompts[obj.name]["explicit"][0]
        r = agent.query(text)
        assert r.route == "concept" and r.route_reason == "an explicit noun phrase"
        assert r.found and _truth(world, agent, r.target_id) == obj.name
        acc = r.accounting
        assert acc["mllm_calls"] == 0 and acc["mllm_rounds"] == 0 and acc["sam_calls"] > 0
        assert acc["sam_calls"] == len(r.global_answers) + len(r.local_answers)
        assert r.mask3d.any() and r.timings["mllm_total"] == 0.0
        # the refined mask is the object's (the field's label of the object, refined)
        labels = agent.engine.labels.cpu().numpy()
        assert (r.mask3d & (labels == r.target_id)).sum() >= 0.8 * r.mask3d.sum()


def test_implicit_query_and_the_override_take_the_mllm_path(world, agent):
    gt = world[3]
    obj = gt.objects[0]
    implicit = gt.prompts[obj.name]["implicit"][0]
    r = agent.query(implicit)
    assert r.route == "mllm" and r.accounting["mllm_calls"] > 0 and r.accounting["mllm_rounds"] >= 1
    explicit = gt.prompts[obj.name]["explicit"][0]
    m = agent.query(explicit, route="mllm")
    c = agent.query(explicit)
    assert (
        m.route == "mllm" and m.route_reason == "asked for (--route mllm)" and m.accounting["mllm_calls"] > 0
    )
    assert c.target_id == m.target_id  # both paths name the same object
    # a concept segmenter does not reason: an implicit sentence forced onto the concept path finds nothing
    f = agent.query(implicit, route="concept")
    assert f.route == "concept" and not f.found and f.accounting["mllm_calls"] == 0


def test_realm_query_cli_reports_the_route(world, capsys):
    root, scene, field, gt, _ = world
    obj = gt.objects[1]
    out = root / "routed"
    args = [
        "query",
        str(scene),
        gt.prompts[obj.name]["explicit"][0],
        "--field",
        str(field),
        "--out",
        str(out),
    ]
    assert main([*args, "--mllm", "sim", "--sam", "sim-concept", *FAST]) == 0
    said = capsys.readouterr().out
    assert "route: concept (an explicit noun phrase); 0 MLLM calls in 0 rounds" in said
    doc = json.loads((out / "result.json").read_text())
    assert doc["route"] == "concept" and doc["accounting"]["mllm_calls"] == 0 and doc["found"]
    assert doc["models"]["segmenter"].startswith("simulated-concept-segmenter")
    assert main([*args, "--mllm", "sim", "--sam", "sim-concept", "--route", "mllm", *FAST]) == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["route"] == "mllm" and doc["accounting"]["mllm_calls"] > 0


def test_set_queries_on_the_concept_path_find_every_instance_with_no_mllm_call(world, agent):
    gt = world[3]
    labels = agent.engine.labels.cpu().numpy()
    names = {i.id: i.name for i in gt.instances}

    def truth(ids):
        return {names[int(np.bincount(gt.gaussian_ids[labels == i]).argmax())] for i in ids}

    cat = next(q for q in gt.set_queries if q["type"] == "category" and len(q["targets"]) == 2)
    r = agent.query(cat["text"], targets="many")
    assert r.route == "concept" and r.route_reason == "an explicit noun phrase (several targets)"
    assert r.found and truth(r.target_ids) == set(cat["targets"])
    assert r.accounting["mllm_calls"] == 0 and r.accounting["sam_calls"] > 0
    absent = next(q for q in gt.set_queries if q["type"] == "absent" and q["kind"] == "explicit")
    a = agent.query(absent["text"], targets="many")
    assert a.route == "concept" and not a.found and a.absent and a.accounting["mllm_calls"] == 0
