"""Simulated grounder, multi-target answers: per-target error model, absent objects, single-query identity."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest
from test_models import INSTANCES, PROMPTS, QUERY_OF, room

from realm.errors import ConfigError
from realm.models._types import MultiGrounder
from realm.sim._models import (
    NEEDS_GT_ERROR,
    SimGrounderConfig,
    SimulatedGrounder,
    SimView,
    make_simulated_grounder,
)

GT = room()
SETS = [
    {"text": "all the mugs", "targets": ["red mug", "blue mug"]},
    {"text": "the red mug and the green book", "targets": ["red mug", "green book"]},
    {"text": "the umbrella", "targets": []},
    {"text": "the tiny cup and the vase", "targets": ["tiny cup", "vase"]},  # neither visible in GT
]
CLEAN = SimGrounderConfig(malformed_rate=0.0)


def grounder(p=0.3, seed=0, cfg=CLEAN):
    return SimulatedGrounder(INSTANCES, PROMPTS, p=p, seed=seed, cfg=cfg, set_queries=SETS)


def answer_ids(m):
    return m.extra["sim_answer_ids"]


def test_is_a_multi_grounder_and_resolves_set_queries():
    g = grounder()
    assert isinstance(g, MultiGrounder)
    assert [r["id"] for r in g.targets_of(" ALL the  mugs")] == [3, 4]
    assert g.targets_of("the umbrella") == [] and g.targets_of("nonsense") is None
    assert [r["id"] for r in g.targets_of("the red mug")] == [3]
    assert g.ground_multi(None, "all the mugs").error == NEEDS_GT_ERROR
    assert "not in the simulation" in g.ground_multi(None, "nonsense", context=SimView("v", GT)).error


def test_p0_boxes_every_visible_target_and_nothing_else():
    g = grounder(p=0.0)
    for v in range(20):
        m = g.ground_multi(None, "all the mugs", context=SimView(f"v{v}", GT))
        assert m.error is None and sorted(answer_ids(m)) == [3, 4] and len(m.boxes) == 2
        assert sorted(b.label for b in m.boxes) == ["blue mug", "red mug"]
        m = g.ground_multi(None, "the umbrella", context=SimView(f"v{v}", GT))
        assert m.absent and not m.boxes and m.error is None and m.explanation
        # both targets barely visible / absent from the view: a clean "none"
        assert g.ground_multi(None, "the tiny cup and the vase", context=SimView(f"v{v}", GT)).absent


def test_wrong_answers_per_target_never_name_another_target():
    g = grounder(p=0.5)
    n_wrong, n = 0, 0
    for v in range(300):
        m = g.ground_multi(None, "the red mug and the green book", context=SimView(f"v{v}", GT))
        assert m.error is None
        outs = m.extra["sim_target_outcomes"]
        assert set(outs) == {3, 5}
        for t, o in outs.items():
            n += 1
            n_wrong += o == "wrong"
            assert (t in answer_ids(m)) is (o == "correct")
        assert len(m.boxes) == len(answer_ids(m)) == len(set(answer_ids(m)))
    assert 0.42 < n_wrong / n < 0.58  # the per-target rate is p


def test_absent_answer_rate_boxes_something_for_absent_objects():
    for rate in (0.0, 0.1, 0.5):
        g = grounder(cfg=SimGrounderConfig(malformed_rate=0.0, absent_answer_rate=rate))
        hits = [
            bool(g.ground_multi(None, "the umbrella", context=SimView(f"v{v}", GT)).boxes) for v in range(600)
        ]
        assert abs(np.mean(hits) - rate) < 0.04, (rate, np.mean(hits))
    g = make_simulated_grounder(
        "sim:p=0.3,absent_answer_rate=0.1", instances=INSTANCES, prompts=PROMPTS, set_queries=SETS
    )
    assert g.cfg.absent_answer_rate == 0.1 and g.targets_of("the umbrella") == []


def test_single_object_queries_answer_exactly_as_ground():
    g = grounder(p=0.4, cfg=SimGrounderConfig(malformed_rate=0.0, absent_answer_rate=0.3))
    for v in range(60):
        gt = GT if v % 2 else np.where(GT == 3, 1, GT)  # red mug hidden in every other view
        for q in [*QUERY_OF.values(), "the red mug"]:
            one = g.ground(None, q, context=SimView(f"v{v}", gt))
            m = g.ground_multi(None, q, context=SimView(f"v{v}", gt))
            assert len(m.boxes) <= 1
            first = m.first()
            assert (first.found, first.box_xyxy, first.label) == (one.found, one.box_xyxy, one.label)
            assert m.absent is (not one.found)


def test_deterministic_and_async_agrees():
    g, h = grounder(seed=2), grounder(seed=2)
    for v in range(10):
        a = g.ground_multi(None, "all the mugs", context=SimView(f"v{v}", GT))
        b = asyncio.run(h.aground_multi(None, "all the mugs", context=SimView(f"v{v}", GT)))
        assert dataclasses.replace(a, latency_s=0) == dataclasses.replace(b, latency_s=0)


def test_malformed_replies_are_errors_not_absent():
    g = grounder(cfg=SimGrounderConfig(malformed_rate=1.0))
    for v in range(40):
        for q in ("all the mugs", "the umbrella"):
            m = g.ground_multi(None, q, context=SimView(f"v{v}", GT))
            assert m.extra["sim_malformed"] in ("truncated", "prose")
            assert m.error is not None and not m.boxes and not m.absent, m


def test_bad_set_queries_are_refused():
    with pytest.raises(ConfigError, match="matches 0 instances"):
        SimulatedGrounder(INSTANCES, PROMPTS, set_queries=[{"text": "x", "targets": ["nope"]}])
    with pytest.raises(ConfigError, match="already means"):
        SimulatedGrounder(INSTANCES, PROMPTS, set_queries=[{"text": "the red mug", "targets": ["blue mug"]}])
    with pytest.raises(ConfigError, match="needs a 'text'"):
        SimulatedGrounder(INSTANCES, PROMPTS, set_queries=[{"targets": []}])
