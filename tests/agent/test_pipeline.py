"""One MLLM round as a pipeline (realm.agent._pipeline): replies finished as they arrive, decided tails
dropped, per-call timeouts and round deadlines, accounting of every call."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from realm.agent._pipeline import ViewJob, run_round, vote_decided
from realm.models._accounting import QueryAccounting, call_rounds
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
