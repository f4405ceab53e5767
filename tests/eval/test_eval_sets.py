"""Scoring set queries: union IoU, Hungarian per-target IoU, target-set precision / recall, absent queries."""

from __future__ import annotations

import numpy as np
import pytest

from realm.errors import ConfigError
from realm.eval import (
    SetScoreConfig,
    aggregate_set_queries,
    mask_iou,
    match_targets,
    score_set_query,
    score_target_ids,
    target_iou_matrix,
    target_masks,
)


def box(y0, y1, x0, x1, shape=(40, 60)):
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


A = {"v0": box(5, 15, 5, 15), "v1": box(5, 15, 10, 20)}  # 100 px per view
B = {"v0": box(20, 30, 30, 50), "v1": box(20, 30, 35, 55)}  # 200 px
C = {"v1": box(0, 4, 0, 4)}  # only in v1


def test_perfect_prediction_in_any_order():
    s = score_set_query([B, A], {"a": A, "b": B}, query="both")
    assert (s.union_iou, s.union_biou, s.tp, s.precision, s.recall) == (1.0, 1.0, 2, 1.0, 1.0)
    assert [(t.object, t.matched, t.iou) for t in s.per_target] == [("a", 1, 1.0), ("b", 0, 1.0)]
    assert s.n_views == 2 and not s.said_absent and s.correct_absent is None


def test_missing_target_and_extra_target():
    s = score_set_query([A], {"a": A, "b": B})
    assert s.recall == 0.5 and s.precision == 1.0 and s.tp == 1
    # union per view: |A| / |A or B| = 100 / 300
    assert s.union_iou == pytest.approx(1 / 3)
    assert [t.matched for t in s.per_target] == [0, None] and s.per_target[1].iou == 0.0
    s = score_set_query([A, B, {"v0": box(0, 40, 55, 60)}], {"a": A, "b": B})
    assert s.precision == pytest.approx(2 / 3) and s.recall == 1.0


def test_hungarian_beats_greedy_and_threshold_decides_tp():
    # greedy would give pred 0 to gt 0 (0.6) and leave pred 1 with gt 1 at 0.1: total 0.7 < 0.5 + 0.55
    iou = np.array([[0.6, 0.5], [0.55, 0.1]])
    assert sorted(match_targets(iou)) == [(0, 1), (1, 0)]
    assert match_targets(np.zeros((2, 0))) == [] and match_targets(np.zeros((1, 1))) == []
    with pytest.raises(ConfigError):
        match_targets(np.zeros(3))
    # a prediction overlapping its object by 1/3 only is matched but no true positive at 0.5
    half = {"v0": box(5, 15, 5, 10), "v1": box(5, 15, 10, 15)}  # 50 px inside A, IoU 0.5
    shifted = {"v0": box(5, 15, 10, 20), "v1": box(5, 15, 15, 25)}  # IoU 50 / 150
    assert score_set_query([half], {"a": A}).tp == 1
    s = score_set_query([shifted], {"a": A})
    assert s.tp == 0 and s.per_target[0].matched == 0 and s.per_target[0].iou == pytest.approx(1 / 3)
    assert score_set_query([shifted], {"a": A}, config=SetScoreConfig(match_iou=0.3)).tp == 1


def test_iou_matrix_uses_each_objects_own_views_and_agrees_with_mask_iou():
    iou, biou = target_iou_matrix([A, C], {"a": A, "c": C})
    assert iou[0, 0] == 1.0 and iou[1, 1] == 1.0 and iou[0, 1] == 0.0 and iou[1, 0] == 0.0
    assert biou.shape == (2, 2)
    p = {"v0": box(5, 15, 8, 18)}
    assert target_iou_matrix([p], {"a": A})[0][0, 0] == pytest.approx((mask_iou(p["v0"], A["v0"]) + 0.0) / 2)
    # uint8 grey masks and a half-size prediction are read as for single objects
    small = {v: (m[::2, ::2].astype(np.uint8) * 255) for v, m in A.items()}
    want = np.mean([mask_iou(small[v], A[v]) for v in A])
    assert want > 0.7 and target_iou_matrix([small], {"a": A})[0][0, 0] == pytest.approx(want)


def test_absent_queries_are_scored_by_not_found():
    ok = score_set_query([], {}, query="the knife")
    assert ok.absent and ok.correct_absent is True and (ok.precision, ok.recall) == (1.0, 1.0)
    wrong = score_set_query([A], {}, query="the knife")
    assert wrong.correct_absent is False and wrong.precision == 0.0 and wrong.n_views == 0
    # "not found" said explicitly wins over stray masks; a present object said absent loses it
    assert score_set_query([A], {}, said_absent=True).correct_absent is True
    lost = score_set_query([A], {"a": A}, said_absent=True)
    assert lost.recall == 0.0 and lost.union_iou == 0.0 and lost.said_absent


def test_explicit_views_score_empty_ground_truth_views():
    # v2 has no named object: an empty prediction there is right (both empty), a mask there is wrong
    s = score_set_query([A], {"a": A}, views=["v0", "v1", "v2"])
    assert s.union_iou == 1.0 and s.n_views == 3
    s = score_set_query([{**A, "v2": box(0, 5, 0, 5)}], {"a": A}, views=["v0", "v1", "v2"])
    assert s.union_iou == pytest.approx(2 / 3)


def test_target_ids():
    s = score_target_ids([3, 4, 4, 9], [3, 4, 5])
    assert (s.tp, s.n_pred, s.n_gt) == (2, 3, 3) and s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(2 / 3)
    assert score_target_ids([], []).precision == 1.0 and score_target_ids([], [1]).recall == 0.0


def test_aggregate():
    scores = [
        score_set_query([A, B], {"a": A, "b": B}),
        score_set_query([A], {"a": A, "b": B}),
        score_set_query([], {}),
        score_set_query([B], {}),
    ]
    t = aggregate_set_queries(scores)
    assert (t.n_present, t.n_absent) == (2, 2)
    assert t.miou == pytest.approx((1 + 1 / 3) / 2) and t.target_miou == pytest.approx(3 / 4)
    assert t.recall == pytest.approx(0.75) and t.precision == 1.0 and t.absent_accuracy == 0.5
    assert t.false_absent_rate == 0.0
    d = t.to_dict()
    assert (
        d["n_present"] == 2 and len(d["queries"]) == 4 and d["queries"][0]["per_target"][0]["object"] == "a"
    )
    md = t.to_markdown()
    assert "| 2 | 66.7 |" in md and "| 2 | 50.0 |" in md
    assert np.isnan(aggregate_set_queries(scores[2:]).miou)
    with pytest.raises(ConfigError):
        aggregate_set_queries([])


def test_target_masks_from_per_view_masks():
    by_view = {"v0": {"a": A["v0"], "b": B["v0"]}, "v1": {"a": A["v1"], "b": B["v1"], "c": C["v1"]}}
    gts = target_masks(["a", "c"], by_view)
    assert set(gts) == {"a", "c"} and set(gts["a"]) == {"v0", "v1"} and set(gts["c"]) == {"v1"}
    assert target_masks([], by_view) == {}
    assert score_set_query([A, C], gts).recall == 1.0
