"""One MLLM round as a pipeline (realm.agent._round): replies finished as they arrive, decided tails
dropped, per-call timeouts and round deadlines, accounting of every call."""

from __future__ import annotations

import asyncio
import dataclasses
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from realm.agent._round import RoundLimits, Stage, TailRule, ViewJob, vote_decided
from realm.agent._round import run_round as _run_round
from realm.errors import ConfigError
from realm.models._accounting import QueryAccounting, call_rounds, current_stage
from realm.models._types import BoxMask, Grounding

H, W = 40, 60


class DelayedGrounder:
    """An in-process grounder whose reply for view ``name`` takes ``delays[name]`` seconds and boxes the
    left half of the image (where the id map shows id 1) or the right half (id 2)."""

    def __init__(self, delays: dict[str, float], side: dict[str, str] | None = None):
        self.delays, self.side = delays, side or {}
        self.name = "delayed-test-grounder"
        self.replied: dict[str, float] = {}

    async def aground(self, image, query, *, context=None):
        await asyncio.sleep(self.delays[context.key])
        self.replied[context.key] = time.perf_counter()
        box = (0.0, 0.0, W / 2, H) if self.side.get(context.key, "left") == "left" else (W / 2, 0.0, W, H)
        return Grounding(found=True, box_xyxy=box, label="thing")


class BoxSegmenter:
    """The box itself as the mask; remembers when each call started."""

    def __init__(self):
        self.started: list[float] = []

    def segment(self, image, box_xyxy, *, image_key=None, **kw):
        self.started.append(time.perf_counter())
        x0, y0, x1, y1 = (int(round(v)) for v in box_xyxy)
        m = np.zeros((H, W), bool)
        m[y0:y1, x0:x1] = True
        return BoxMask(mask=m, score=1.0)


class _Hooks(Stage):
    """A stage whose hooks are the test's functions."""

    def __init__(self, jobs, decide=None, extend=None):
        super().__init__(jobs)
        self._decide, self._extend = decide, extend

    def decided(self, answers, outstanding):
        return bool(self._decide and self._decide(answers, outstanding))

    def extend(self, answers, outstanding):
        return (self._extend(answers, outstanding) or []) if self._extend else []


def run_round(grounder, segmenter, query, jobs, *, decide=None, extend=None, **limits):
    return _run_round(grounder, segmenter, query, _Hooks(jobs, decide, extend), RoundLimits(**limits))


class _Ctx:
    def __init__(self, key):
        self.key = key


def _jobs(names):
    ids = np.ones((H, W), np.int32)
    ids[:, W // 2 :] = 2
    img = np.zeros((H, W, 3), np.uint8)
    return [ViewJob(n, img, ids, _Ctx(n)) for n in names]


def _votes(ans):
    v: dict[int, int] = {}
    for a in ans.values():
        if a.target_id is not None:
            v[a.target_id] = v.get(a.target_id, 0) + 1
    return v


def test_replies_are_finished_as_they_arrive():
    names = ["a", "b", "c", "slow"]
    g = DelayedGrounder({"a": 0.02, "b": 0.03, "c": 0.04, "slow": 0.6})
    seg = BoxSegmenter()
    t0 = time.perf_counter()
    rnd = run_round(g, seg, "the thing", _jobs(names), concurrency=8)
    assert [a.target_id for a in rnd.answers] == [1, 1, 1, 1] and rnd.dropped == []
    # SAM ran for the fast replies before the slowest reply came back
    assert min(seg.started) < g.replied["slow"]
    assert rnd.first_sam_s is not None and rnd.first_sam_s < 0.5 <= rnd.wall_s
    assert 3 == sum(s < g.replied["slow"] for s in seg.started)
    assert rnd.wall_s < time.perf_counter() - t0 + 1e-6


def test_decided_votes_drop_the_slow_tail():
    names = ["a", "b", "c", "d", "tail"]
    g = DelayedGrounder({n: 0.02 for n in names[:4]} | {"tail": 5.0})
    acc = QueryAccounting()
    with acc.activate():
        rnd = run_round(
            g,
            BoxSegmenter(),
            "the thing",
            _jobs(names),
            decide=lambda ans, out: vote_decided(_votes(ans), len(out), margin=2),
        )
    assert rnd.wall_s < 2.0 and rnd.dropped == [4]
    assert rnd.answers[4].grounding.error == "dropped: the votes already decided"
    assert [a.target_id for a in rnd.answers[:4]] == [1, 1, 1, 1]
    s = acc.summary()
    assert s["mllm_calls"] == 5 and s["mllm_cancelled"] == 1 and s["sam_calls"] == 4
    # a close vote is not decided: the tail is waited for
    assert not vote_decided({1: 3, 2: 1}, 1, margin=2) and vote_decided({1: 4, 2: 0}, 1, margin=2)


def test_timeout_and_round_deadline_bound_a_round():
    names = ["a", "b", "tail"]
    delays = {"a": 0.02, "b": 0.02, "tail": 5.0}
    rnd = run_round(DelayedGrounder(delays), BoxSegmenter(), "q", _jobs(names), call_timeout_s=0.3)
    assert rnd.dropped == [2] and "timeout" in rnd.answers[2].grounding.error and rnd.wall_s < 2.0
    rnd = run_round(DelayedGrounder(delays), BoxSegmenter(), "q", _jobs(names), deadline_s=0.3)
    assert rnd.dropped == [2] and "deadline" in rnd.answers[2].grounding.error and rnd.wall_s < 2.0
    assert [a.target_id for a in rnd.answers[:2]] == [1, 1]


def test_extend_adds_views_to_the_same_round():
    names = ["a", "b", "c", "d"]
    g = DelayedGrounder({"a": 0.02, "b": 0.3, "c": 0.3, "d": 0.3, "x": 0.05, "y": 0.05})
    added = []

    def extend(ans, out):
        if len(ans) >= 1 and not added:
            added.append(True)
            return _jobs(["x", "y"])
        return []

    acc = QueryAccounting()
    with acc.activate():
        rnd = run_round(g, BoxSegmenter(), "q", _jobs(names), extend=extend)
    assert [j.name for j in rnd.jobs] == names + ["x", "y"] and len(rnd.answers) == 6
    rounds = call_rounds(acc.of_kind("mllm"))
    assert len(rounds) == 1 and sum(len(r) for r in rounds) == acc.summary()["mllm_calls"] == 6


def test_tail_rule_waits_for_a_quorum_then_for_grace_times_the_median():
    rule = TailRule(quorum=0.75, grace=1.5)
    # 8 calls: 5 replies are fewer than the quorum of 6, whatever the outstanding calls' age
    assert rule.wait_s(8, [1.0] * 5, [9.0, 9.0, 9.0]) is None
    # 6 replies at a median of 1.0 s: the outstanding calls (1.2 s and 1.4 s old) are dropped at 1.5 s,
    # i.e. once the youngest has run 0.3 s more
    assert abs(rule.wait_s(8, [0.9, 1.0, 1.0, 1.0, 1.1, 1.2], [1.4, 1.2]) - 0.3) < 1e-9
    assert rule.wait_s(8, [1.0] * 6, [1.6, 1.5]) <= 0
    assert rule.wait_s(8, [1.0] * 6, [4.0, None]) is None  # a call still queued: not yet
    assert rule.wait_s(8, [1.0] * 8, []) is None  # nothing outstanding
    assert TailRule(quorum=1.0, grace=1.5).wait_s(8, [1.0] * 7, [9.0]) is None  # 1.0: never
    assert TailRule(quorum=0.0, grace=1.5).wait_s(4, [], [9.0]) is None  # at least one reply
    assert TailRule(quorum=0.7, grace=1.0).wait_s(10, [1.0] * 7, [1.0, 1.0, 1.0]) <= 0  # 7 of 10 suffice
    with pytest.raises(ConfigError, match="grace 0.5"):
        TailRule(quorum=0.75, grace=0.5)


def test_tail_rule_ends_a_round_without_its_slow_reply():
    names = ["a", "b", "c", "d", "e", "f", "g", "slow"]
    delays = {n: 0.05 for n in names[:-1]} | {"slow": 5.0}
    acc = QueryAccounting()
    with acc.activate():
        rnd = run_round(DelayedGrounder(delays), BoxSegmenter(), "q", _jobs(names), tail=TailRule(0.75, 1.5))
    assert rnd.dropped == rnd.tail_dropped == [7] and rnd.wall_s < 2.0
    assert rnd.answers[7].grounding.error.startswith("dropped: slow tail")
    assert [a.target_id for a in rnd.answers[:7]] == [1] * 7
    s = acc.summary()
    assert s["mllm_calls"] == 8 and s["mllm_cancelled"] == 1 and s["sam_calls"] == 7
    assert s["mllm_rounds"] == 1 and s["mllm_round_s"][0] < 2.0
    # three slow replies of 8 leave 5 in, fewer than the quorum: the round waits for the next reply
    delays |= {"f": 0.6, "g": 0.6, "slow": 0.6}
    rnd = run_round(DelayedGrounder(delays), BoxSegmenter(), "q", _jobs(names), tail=TailRule(0.75, 1.5))
    assert rnd.wall_s >= 0.6 and len(rnd.tail_dropped) <= 2
    # without the rule (the default) every reply is waited for
    delays["slow"] = 0.8
    rnd = run_round(DelayedGrounder(delays), BoxSegmenter(), "q", _jobs(names))
    assert rnd.dropped == [] and rnd.wall_s >= 0.8 and [a.target_id for a in rnd.answers] == [1] * 8


class _SlowLocalCall:
    """The simulated grounder (an evaluation tool) with ``base_s`` per call, and the first call of the
    ``stage`` stage taking ``slow_s`` (one slow reply in that round)."""

    def __init__(self, inner, base_s: float, slow_s: float, stage: str = "local"):
        self.inner, self.base_s, self.slow_s, self.slowed = inner, base_s, slow_s, 0
        self.name, self.stage = inner.name, stage

    async def aground(self, image, query, *, context=None):
        slow = current_stage() == self.stage and not self.slowed
        self.slowed += slow
        await asyncio.sleep(self.slow_s if slow else self.base_s)
        return self.inner.ground(image, query, context=context)


def test_tail_rule_in_a_query_and_the_result_unchanged_with_it_off():
    """With ``drop_tail`` off (the default) a slow local reply is waited for and the query's result equals
    the one without a slow reply (whatever ``tail_quorum`` / ``tail_grace`` say); with it on the local
    round ends without that reply (booked as cancelled) and the target is still found."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "field"))
    from _scenes import orbit, spheres_scene

    from realm.agent import GroundTruthOracle, QueryConfig, QueryEngine
    from realm.field import IdentityField
    from realm.sim import make_simulated_grounder, make_simulated_segmenter

    scene, gid = spheres_scene(per_sphere=300, ground=1500)
    k = int(gid.max())
    emb = torch.eye(k)  # a field straight from the ground-truth ids: no training
    field = IdentityField(features=emb[torch.as_tensor(gid) - 1], weight=10 * emb, bias=torch.zeros(k))
    instances = [{"id": 1, "name": "ground", "category": "floor", "kind": "room", "color": [0.5] * 3}]
    instances += [{"id": 3, "name": "green_ball", "category": "ball", "kind": "object", "color": [0, 1, 0]}]
    prompts = {"green_ball": {"explicit": ["the green ball"]}}
    oracle = GroundTruthOracle(scene, torch.as_tensor(gid), backend="torch")
    eng = QueryEngine(
        scene,
        field,
        orbit(16, 4.0, 0.0),
        cfg=QueryConfig(render_max_side=96, n_cluster=8, steps=5, local_scale=1.0, refine_max_side=48),
        backend="torch",
        ground_truth=oracle,
    )
    sim = make_simulated_grounder("sim:p=0", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")

    def run(slow_s, stage="local", **cfg):
        g = _SlowLocalCall(sim, 0.05, slow_s, stage)
        return eng.run("the green ball", g, seg, cfg=dataclasses.replace(eng.cfg, **cfg)), g

    def summary(r):
        keys = ("global_answers", "verify_answers", "local_answers")
        return {k: [{f: v for f, v in a.items() if f != "timings_s"} for a in r.to_json()[k]] for k in keys}

    base, _ = run(0.05)
    assert base.found and base.target_id == 3 and len(base.local_answers) >= 4
    off, g = run(1.5, tail_quorum=0.5, tail_grace=1.1)
    assert g.slowed == 1 and off.accounting["mllm_round_s"][-1] >= 1.5
    assert off.target_id == base.target_id and off.votes == base.votes and off.local_views == base.local_views
    assert summary(off) == summary(base)
    assert np.array_equal(off.mask3d, base.mask3d) and np.array_equal(off.coarse_mask3d, base.coarse_mask3d)
    on, g = run(1.5, drop_tail=True, tail_grace=4.0)
    assert g.slowed == 1 and on.target_id == base.target_id and on.accounting["mllm_round_s"][-1] < 1.2
    errors = [a.grounding.error or "" for a in on.local_answers]
    assert sum(e.startswith("dropped: slow tail") for e in errors) == 1, errors
    assert on.accounting["mllm_cancelled"] == 1
    assert on.accounting["stages"]["local"]["mllm_calls"] == len(on.local_answers)
    # the global round drops its slow reply too (drop_tail_global, on with drop_tail) and the target stays;
    # the dropped reply counts as a possible vote for the runner-up in the verification decision
    on, g = run(1.5, "global", drop_tail=True, tail_grace=4.0)
    assert g.slowed == 1 and on.target_id == base.target_id and on.accounting["mllm_round_s"][0] < 1.2
    assert sum((a.grounding.error or "").startswith("dropped: slow tail") for a in on.global_answers) == 1
    local_only, g = run(1.5, "global", drop_tail=True, drop_tail_global=False, tail_grace=4.0)
    assert g.slowed == 1 and local_only.accounting["mllm_round_s"][0] >= 1.5
    lead = max(base.votes.values())
    cfg = dataclasses.replace(eng.cfg, verify_margin=2)
    from realm.agent._single import undecided

    assert not undecided(Counter({3: lead}), cfg) and undecided(Counter({3: 2}), cfg, unseen=1)
    assert undecided(Counter({3: 4, 1: 1}), cfg, unseen=2) and not undecided(Counter({3: 4, 1: 1}), cfg)
