"""Synthetic queries about zero, one or several objects: generation, queries.json, loading, old readers."""

from __future__ import annotations

import json

import numpy as np

from realm.eval import read_prompts
from realm.sim import SynthConfig, generate_scene, load_ground_truth, write_scene
from realm.sim._catalog import CATEGORIES
from realm.sim._models import SimulatedGrounder
from realm.sim._prompts import KNOWLEDGE, ObjectFacts, make_prompts, make_set_queries, plural

FACTS = [
    ObjectFacts("red_mug", "mug", "red", np.array([0.0, 0.0, 0.8]), "table"),
    ObjectFacts("blue_mug", "mug", "blue", np.array([0.3, 0.0, 0.8]), "table"),
    ObjectFacts("green_book", "book", "green", np.array([0.1, 0.2, 0.8]), "table"),
    ObjectFacts("yellow_ball", "ball", "yellow", np.array([1.0, 1.0, 0.0]), "floor"),
]


def by_type(queries, typ):
    return {q["text"]: q["targets"] for q in queries if q["type"] == typ}


def test_set_queries_name_categories_lookalikes_pairs_and_absent_objects():
    prompts = make_prompts(FACTS)
    qs = make_set_queries(FACTS, prompts)
    assert by_type(qs, "category") == {
        "all the balls": ["yellow_ball"],
        "all the books": ["green_book"],
        "all the mugs": ["blue_mug", "red_mug"],
    }
    assert by_type(qs, "lookalike") == {"the blue mug and the red mug": ["blue_mug", "red_mug"]}
    pairs = by_type(qs, "pair")
    # each object (by name) with its nearest other-category object on its support, each pair once;
    # the ball has none on the floor and takes the nearest anywhere
    assert pairs == {
        "the blue mug and the green book": ["blue_mug", "green_book"],
        "the green book and the red mug": ["green_book", "red_mug"],
        "the yellow ball and the green book": ["green_book", "yellow_ball"],
    }
    absent = [q for q in qs if q["type"] == "absent"]
    missing = set(CATEGORIES) - {"mug", "book", "ball"}
    assert {q["category"] for q in absent} == missing and len(absent) == 2 * len(missing)
    assert all(q["targets"] == [] for q in absent)
    assert {"the candle", KNOWLEDGE["candle"].questions[0]} <= {q["text"] for q in absent}
    assert {q["kind"] for q in absent} == {"explicit", "implicit"}
    # the simulated grounder accepts them beside the single-object prompts
    rows = [
        {"id": i + 1, "name": f.name, "category": f.category, "kind": "object"} for i, f in enumerate(FACTS)
    ]
    g = SimulatedGrounder(rows, prompts, set_queries=qs)
    assert [r["name"] for r in g.targets_of("all the mugs")] == ["red_mug", "blue_mug"]


def test_plural():
    assert [plural(n) for n in ("mug", "gift box", "die", "battery", "soda can")] == [
        "mugs",
        "gift boxes",
        "dice",
        "batteries",
        "soda cans",
    ]


def test_written_scene_has_queries_json_and_old_readers_still_work(tmp_path):
    cfg = SynthConfig.preset(
        "small", seed=11, num_objects=4, width=64, height=48, num_train_views=2, num_test_views=1
    )
    synth = generate_scene(cfg)
    out = write_scene(synth, tmp_path / "scene", render_backend="torch", device="cpu", progress=False)
    data = json.loads((out / "queries.json").read_text())
    assert data["format_version"] == 1 and data["queries"] == synth.set_queries
    names = {o.name for o in synth.objects}
    assert all(set(q["targets"]) <= names for q in data["queries"])
    assert {q["type"] for q in data["queries"]} >= {"category", "pair", "absent"}
    gt = load_ground_truth(out)
    assert gt.set_queries == synth.set_queries
    # prompts.json is unchanged: object -> {"explicit", "implicit"}, read as before
    assert json.loads((out / "prompts.json").read_text()) == synth.prompts
    assert set(read_prompts(out / "prompts.json")) == names
    (out / "queries.json").unlink()  # a scene written before queries.json existed
    assert load_ground_truth(out).set_queries == []
