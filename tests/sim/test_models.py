"""Simulated grounder / segmenter: determinism, error rates, parser round trip (hand-made GT maps)."""

from __future__ import annotations

import asyncio
import dataclasses
import random
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from realm.errors import ConfigError, ModelError
from realm.models._types import Grounder
from realm.sim._models import (
    NEEDS_GT_ERROR,
    SimGrounderConfig,
    SimSegmenterConfig,
    SimulatedGrounder,
    SimulatedSegmenter,
    SimView,
    make_simulated_grounder,
    make_simulated_segmenter,
)

H, W = 120, 160
INSTANCES = [
    {"id": 1, "name": "wall", "category": "wall", "kind": "room"},
    {"id": 2, "name": "floor", "category": "floor", "kind": "room"},
    {"id": 3, "name": "red mug", "category": "mug", "kind": "object"},
    {"id": 4, "name": "blue mug", "category": "mug", "kind": "object"},
    {"id": 5, "name": "green book", "category": "book", "kind": "object"},
    {"id": 6, "name": "table", "category": "table", "kind": "furniture"},
    {"id": 7, "name": "tiny cup", "category": "cup", "kind": "object"},
    {"id": 8, "name": "vase", "category": "vase", "kind": "object"},
    {"id": 9, "name": "floor lamp", "category": "lamp", "kind": "furniture"},
]
ROW = {r["id"]: r for r in INSTANCES}
PROMPTS = {
    "red mug": {"explicit": ["the red mug"], "implicit": ["something red to drink coffee from"]},
    "blue mug": {"explicit": ["the blue mug"], "implicit": ["a blue cup for tea"]},
    "green book": {"explicit": ["the green book"], "implicit": ["something to read"]},
    "table": {"explicit": ["the table"], "implicit": ["where can I put my plate?"]},
    "tiny cup": {"explicit": ["the tiny cup"], "implicit": []},
    "vase": {"explicit": ["the vase"], "implicit": ["where do the flowers go?"]},
    "floor lamp": {"explicit": ["the floor lamp"], "implicit": ["what lights the room at night?"]},
}
QUERY_OF = {3: "the red mug", 4: "the blue mug", 5: "the green book", 6: "the table", 9: "the floor lamp"}


def room() -> np.ndarray:
    """(H, W) id map: wall, floor, an empty window, a table with two mugs and a book, a 4x4 cup, a thin lamp."""
    gt = np.ones((H, W), np.int32)
    gt[90:, :] = 2
    gt[:20, 110:150] = 0
    gt[50:90, 10:140] = 6
    gt[30:50, 20:40] = 3
    gt[30:50, 50:70] = 4
    gt[40:50, 100:130] = 5
    gt[46:50, 80:84] = 7  # 16 px: barely visible
    gt[25:85, 150:153] = 9  # 3 px wide: thin
    return gt


def bbox(gt: np.ndarray, i: int) -> np.ndarray:
    ys, xs = np.nonzero(gt == i)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)


def answered_id(gt: np.ndarray, box) -> int:
    """The instance of GT (the module's map) whose tight box is closest (L1) to ``box``."""
    assert gt is GT
    return int(GT_IDS[np.abs(GT_BOXES - np.asarray(box)).sum(1).argmin()])


def strip_latency(g):
    return dataclasses.replace(g, latency_s=0.0)


GT = room()
GT_IDS = np.array([i for i in np.unique(GT) if i > 0])
GT_BOXES = np.stack([bbox(GT, i) for i in GT_IDS])
NO_MALFORMED = SimGrounderConfig(malformed_rate=0.0)


def test_is_a_grounder_named_simulated():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=0)
    assert isinstance(g, Grounder)
    assert g.name == "simulated-grounder(p=0.3,seed=0)"
    ans = g.ground(None, "the red mug", context=SimView("v", GT))
    assert ans.extra["simulated"] is True
    assert SimulatedSegmenter(seed=2).name == "simulated-segmenter(seed=2)"


def test_deterministic_regardless_of_order_and_threads():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=0)
    jobs = [(f"view{v}", q) for v in range(30) for q in QUERY_OF.values()]
    seq = [strip_latency(g.ground(None, q, context=SimView(k, GT))) for k, q in jobs]
    order = list(range(len(jobs)))
    random.Random(0).shuffle(order)
    with ThreadPoolExecutor(4) as ex:
        shuffled = list(
            ex.map(
                lambda i: strip_latency(g.ground(None, jobs[i][1], context=SimView(jobs[i][0], GT))), order
            )
        )
    assert [shuffled[order.index(i)] for i in range(len(jobs))] == seq
    again = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=0)
    assert [strip_latency(again.ground(None, q, context=SimView(k, GT))) for k, q in jobs] == seq
    other = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=1)
    assert [strip_latency(other.ground(None, q, context=SimView(k, GT))) for k, q in jobs] != seq


def test_query_matching_is_case_and_space_insensitive_and_async_agrees():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=4)
    v = SimView("v7", GT)
    a = strip_latency(g.ground(None, "the red mug", context=v))
    b = strip_latency(g.ground(None, "  The   RED mug ", context=v))
    assert a.box_xyxy == b.box_xyxy and a.label == b.label
    c = strip_latency(asyncio.run(g.aground(None, "Something red to drink coffee FROM", context=v)))
    assert c.extra["sim_target_id"] == 3
    d = strip_latency(g.ground(None, "something red to drink coffee from", context=v))
    assert c == d


def test_p0_boxes_every_visible_target_up_to_jitter():
    cfg = SimGrounderConfig(malformed_rate=0.0)
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.0, seed=0, cfg=cfg)
    for v in range(40):
        for i, q in QUERY_OF.items():
            ans = g.ground(np.zeros((H, W, 3), np.uint8), q, context=SimView(f"v{v}", GT))
            assert ans.found and ans.error is None, ans
            truth = bbox(GT, i)
            size = np.array([truth[2] - truth[0], truth[3] - truth[1]] * 2)
            tol = cfg.jitter_max_sigmas * cfg.jitter_frac * size + 0.5 + 1e-9
            err = np.abs(np.array(ans.box_xyxy) - truth)
            assert np.all((err <= tol) | (err <= 1.0)), (q, ans.box_xyxy, truth)  # >= 1 px side kept
            assert ans.label == ROW[i]["name"] and ans.category == ROW[i]["category"]
            assert ROW[i]["name"] in ans.explanation
    # with zero jitter the box is exactly the tight box of the GT pixels
    exact = SimulatedGrounder(
        INSTANCES, PROMPTS, p=0.0, cfg=SimGrounderConfig(malformed_rate=0, jitter_frac=0)
    )
    for i, q in QUERY_OF.items():
        assert exact.ground(None, q, context=SimView("x", GT)).box_xyxy == tuple(bbox(GT, i))


def test_wrong_answer_rate_matches_p_and_prefers_look_alikes():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=0, cfg=NO_MALFORMED)
    answers = [
        answered_id(GT, g.ground(None, "the red mug", context=SimView(f"v{v}", GT)).box_xyxy)
        for v in range(2000)
    ]
    wrong = np.mean([a != 3 for a in answers])
    assert abs(wrong - 0.3) < 0.04, wrong
    assert set(answers) <= {3, 4, 5, 6, 9}  # never a room, never the barely visible cup

    # At p=1 every answer is a distractor drawn with the documented weights.
    cfg = NO_MALFORMED
    g1 = SimulatedGrounder(INSTANCES, PROMPTS, p=1.0, seed=0, cfg=cfg)
    got = [
        answered_id(GT, g1.ground(None, "the red mug", context=SimView(f"v{v}", GT)).box_xyxy)
        for v in range(2000)
    ]
    cand = [4, 5, 6, 9]
    cent = {i: np.argwhere(GT == i).mean(0) for i in [3, *cand]}  # (row, col) centroids
    diag = np.hypot(H, W)
    w = np.array(
        [
            cfg.base_weight
            + cfg.same_category_weight * (ROW[i]["category"] == "mug")
            + cfg.neighbour_weight * np.exp(-np.linalg.norm(cent[i] - cent[3]) / (cfg.neighbour_scale * diag))
            for i in cand
        ]
    )
    expected = w / w.sum()
    freq = np.array([np.mean([a == i for a in got]) for i in cand])
    assert 3 not in got
    np.testing.assert_allclose(freq, expected, atol=0.04)
    assert freq[0] > 0.5  # the other mug, right next to it, is the usual confusion


def test_wrong_answers_grow_monotonically_with_p():
    views = [SimView(f"v{v}", GT) for v in range(300)]
    low = SimulatedGrounder(INSTANCES, PROMPTS, p=0.1, cfg=NO_MALFORMED)
    high = SimulatedGrounder(INSTANCES, PROMPTS, p=0.4, cfg=NO_MALFORMED)
    wl = {v.key for v in views if low.ground(None, "the blue mug", context=v).extra["sim_outcome"] == "wrong"}
    wh = {
        v.key for v in views if high.ground(None, "the blue mug", context=v).extra["sim_outcome"] == "wrong"
    }
    assert wl < wh  # same draws, a larger p only adds errors


def test_malformed_rate_is_respected_and_parser_reports_errors():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.0, seed=0, cfg=SimGrounderConfig(malformed_rate=0.1))
    res = [g.ground(None, "the green book", context=SimView(f"v{v}", GT)) for v in range(2000)]
    bad = [r for r in res if r.error is not None]
    assert abs(len(bad) / len(res) - 0.1) < 0.02, len(bad)
    assert all(not r.found and r.box_xyxy is None and r.extra["sim_malformed"] for r in bad)
    assert {r.extra["sim_malformed"] for r in bad} == {"truncated", "prose"}
    assert all(r.extra["sim_malformed"] is None for r in res if r.error is None)
    assert all(r.raw_text.startswith('{"found": true, "bbox_2d": [') for r in res if r.error is None)
    clean = SimulatedGrounder(INSTANCES, PROMPTS, p=0.0, seed=0, cfg=NO_MALFORMED)
    assert all(clean.ground(None, "the green book", context=SimView(f"v{v}", GT)).found for v in range(300))


def test_not_found_when_target_is_barely_visible_or_absent():
    g = SimulatedGrounder(INSTANCES, PROMPTS, p=0.3, seed=0, cfg=NO_MALFORMED)
    for v in range(50):
        for q, outcome in (("the tiny cup", "not_visible"), ("the vase", "not_visible")):
            ans = g.ground(None, q, context=SimView(f"v{v}", GT))
            assert not ans.found and ans.box_xyxy is None and ans.error is None, ans
            assert ans.extra["sim_outcome"] == outcome
    # occlude the red mug down to 39 px (below min_visible_px=40) / 40 px (visible)
    for keep, found in ((39, False), (40, True)):
        gt = GT.copy()
        ys, xs = np.nonzero(gt == 3)
        gt[ys[keep:], xs[keep:]] = 4
        ans = SimulatedGrounder(INSTANCES, PROMPTS, p=0.0, cfg=NO_MALFORMED).ground(
            None, "the red mug", context=SimView("o", gt)
        )
        assert ans.found is found
    # hallucination when the target is absent happens only if configured
    hal = SimulatedGrounder(
        INSTANCES, PROMPTS, cfg=SimGrounderConfig(malformed_rate=0.0, absent_answer_rate=1.0)
    )
    assert hal.ground(None, "the vase", context=SimView("h", GT)).found


def test_errors_without_view_or_for_unknown_query():
    g = SimulatedGrounder(INSTANCES, PROMPTS)
    ans = g.ground(None, "the red mug")
    assert not ans.found and ans.error == NEEDS_GT_ERROR and ans.extra["simulated"] is True
    ans = g.ground(None, "the purple elephant", context=SimView("v", GT))
    assert not ans.found and "not in the simulation's prompt table" in ans.error
    with pytest.raises(ConfigError):
        g.ground(np.zeros((10, 10, 3), np.uint8), "the red mug", context=SimView("v", GT))
    with pytest.raises(ConfigError):
        SimulatedGrounder(INSTANCES, {"red mug": {"explicit": ["x"]}, "blue mug": {"explicit": ["X "]}})
    with pytest.raises(ConfigError):
        SimulatedGrounder(INSTANCES, {"unicorn": {"explicit": ["a unicorn"]}})
    assert g.target_of("THE VASE")["id"] == 8 and g.target_of("nope") is None
    rec = dataclasses.make_dataclass("Rec", ["id", "name", "category", "kind"])
    recs = SimulatedGrounder([rec(**r) for r in INSTANCES], PROMPTS, p=0.3, seed=0)
    v = SimView("rec", GT)
    assert strip_latency(recs.ground(None, "the red mug", context=v)) == strip_latency(
        g.ground(None, "the red mug", context=v)
    )
    one = SimulatedGrounder(INSTANCES, {"vase": {"explicit": "the vase", "implicit": ["for flowers"]}})
    assert one.target_of("for flowers")["id"] == 8 and one.target_of("the vase")["id"] == 8
    assert one.target_of("vase")["id"] == 8 and one.target_of("t") is None  # name alias; no characters


def test_grounder_factory_specs():
    g = make_simulated_grounder("sim", instances=INSTANCES, prompts=PROMPTS)
    assert (g.p, g.seed) == (0.3, 0)
    g = make_simulated_grounder("sim:p=0.15,seed=7", instances=INSTANCES, prompts=PROMPTS)
    assert g.name == "simulated-grounder(p=0.15,seed=7)"
    g = make_simulated_grounder("sim:p=0,malformed_rate=0.5", instances=INSTANCES, prompts=PROMPTS)
    assert g.cfg.malformed_rate == 0.5 and g.p == 0.0
    for bad in [
        "simx",
        "sim:",
        "sim:p",
        "sim:q=1",
        "sim:p=abc",
        "sim:p=2",
        "sim:seed=1.5",
        "sim:p=0.1,p=0.2",
        "qwen:x",
    ]:
        with pytest.raises(ConfigError):
            make_simulated_grounder(bad, instances=INSTANCES, prompts=PROMPTS)


# ------------------------------------------------------------------------------------------- segmenter

CLEAN_SEG = SimSegmenterConfig(max_boundary_px=0, leak_rate=0.0)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("pad", [0, 3])
def test_segmenter_without_noise_returns_the_gt_instance(pad):
    seg = SimulatedSegmenter(cfg=CLEAN_SEG)
    for i in [3, 4, 5, 9]:
        b = bbox(GT, i) + np.array([-pad, -pad, pad, pad])
        out = seg.segment(np.zeros((H, W, 3), np.uint8), tuple(b), image_key="k", context=SimView("k", GT))
        assert out.mask.shape == (H, W) and out.mask.dtype == bool
        assert iou(out.mask, GT == i) == 1.0 and out.score == 1.0


def test_segmenter_pick_rules_for_a_thin_object():
    box = tuple(bbox(GT, 9) + np.array([-3, -3, 3, 3]))  # pole: 3 of every 9 columns in the box
    v = SimView("k", GT)
    by_iou = SimulatedSegmenter(cfg=CLEAN_SEG).segment(None, box, context=v)
    by_majority = SimulatedSegmenter(cfg=dataclasses.replace(CLEAN_SEG, pick="majority")).segment(
        None, box, context=v
    )
    assert iou(by_iou.mask, GT == 9) == 1.0
    assert by_majority.mask.any() and not (by_majority.mask & (GT == 9)).any()  # the wall behind it


def test_segmenter_default_noise_keeps_masks_close_and_scores_them():
    seg = SimulatedSegmenter(seed=0)
    ious = []
    for k in range(100):
        for i in [3, 5, 6]:
            b = tuple(bbox(GT, i) + np.array([-2, -2, 2, 2]))
            out = seg.segment(None, b, image_key=f"v{k}", context=SimView(f"v{k}", GT))
            clean = GT == i  # the GT instance lies fully inside the box
            assert not (out.mask & ~_box_mask(b)).any()  # restricted to the box
            assert abs(out.score - iou(out.mask, clean)) < 1e-9
            ious.append(iou(out.mask, clean))
    assert np.mean(ious) > 0.8 and np.min(ious) > 0.3
    assert np.mean(np.array(ious) == 1.0) > 0.1  # radius 0 (or leak-free dilation into nothing) happens


def test_segmenter_boundary_radius_is_capped_for_small_masks():
    seg = SimulatedSegmenter(seed=0, cfg=SimSegmenterConfig(leak_rate=0.0))  # max 2 px, frac 0.1
    cup = tuple(bbox(GT, 7))  # 4x4: round(0.1 * 4) = 0 px
    mug = tuple(bbox(GT, 3))  # 20x20: round(0.1 * 20) = 2 px
    cup_ious = {
        iou(seg.segment(None, cup, image_key=f"c{k}", context=SimView("v", GT)).mask, GT == 7)
        for k in range(50)
    }
    mug_ious = {
        round(iou(seg.segment(None, mug, image_key=f"m{k}", context=SimView("v", GT)).mask, GT == 3), 4)
        for k in range(200)
    }
    assert cup_ious == {1.0}
    # radius -2, -1, 0 inside a tight box (dilation is clipped by it): 16x16, 18x18 and 20x20 of 20x20
    assert mug_ious == {0.64, 0.81, 1.0}


def _box_mask(b) -> np.ndarray:
    m = np.zeros((H, W), bool)
    x0, y0, x1, y1 = (int(v) for v in (np.floor(b[0]), np.floor(b[1]), np.ceil(b[2]), np.ceil(b[3])))
    m[max(y0, 0) : y1, max(x0, 0) : x1] = True
    return m


def test_segmenter_leaks_at_the_configured_rate():
    seg = SimulatedSegmenter(seed=0, cfg=SimSegmenterConfig(max_boundary_px=0, leak_rate=0.2))
    b = tuple(bbox(GT, 3) + np.array([-3, -3, 3, 3]))  # the mug, with table and wall in the box
    leaked = 0
    for k in range(1000):
        out = seg.segment(None, b, image_key=f"v{k}", context=SimView("same", GT))
        extra = out.mask & (GT != 3)
        assert (out.mask & (GT == 3)).sum() == (GT == 3).sum()
        if extra.any():
            leaked += 1
            ids = np.unique(GT[extra])
            assert len(ids) == 1 and ids[0] in (1, 6)  # one touching instance, all its pixels in the box
            assert extra.sum() == ((GT == ids[0]) & _box_mask(b)).sum()
            assert out.score < 1.0
    assert abs(leaked / 1000 - 0.2) < 0.04, leaked


def test_segmenter_determinism_and_errors():
    seg = SimulatedSegmenter(seed=1)
    v = SimView("v", GT)
    b = tuple(bbox(GT, 6))
    a1 = seg.segment(None, b, image_key="a", context=v)
    a2 = SimulatedSegmenter(seed=1).segment(None, b, image_key="a", context=v)
    assert np.array_equal(a1.mask, a2.mask) and a1.score == a2.score
    masks = [seg.segment(None, b, image_key=f"k{i}", context=v).mask for i in range(20)]
    assert any(not np.array_equal(masks[0], m) for m in masks[1:])
    with pytest.raises(ModelError):
        seg.segment(None, b)
    empty = seg.segment(None, (115, 2, 145, 18), context=v)  # the empty window
    assert not empty.mask.any() and empty.score == 0.0
    assert not seg.segment(None, (200, 200, 300, 300), context=v).mask.any()


def test_segmenter_factory_specs():
    s = make_simulated_segmenter("sim")
    assert s.seed == 0 and s.cfg == SimSegmenterConfig()
    s = make_simulated_segmenter("sim:seed=3,leak_rate=0.5,pick=majority")
    assert s.seed == 3 and s.cfg.leak_rate == 0.5 and s.cfg.pick == "majority"
    for bad in ["sam", "sim:leak_rate=2", "sim:pick=best", "sim:max_boundary_px=-1", "sim:p=0.3"]:
        with pytest.raises(ConfigError):
            make_simulated_segmenter(bad)
