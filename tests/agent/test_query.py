"""LMSeg and the global-to-local agent with the simulated models (evaluation tools) on a small scene."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "field"))
from _scenes import COLORS, orbit, spheres_scene  # noqa: E402

from realm.agent import GroundTruthOracle, QueryConfig, QueryEngine, lmseg  # noqa: E402
from realm.bench._accuracy import CachedOracle  # noqa: E402
from realm.field import labels_field, lift_masks  # noqa: E402
from realm.sim import make_simulated_grounder, make_simulated_segmenter, simulate_instance_masks  # noqa: E402

NAMES = ["red", "green", "blue", "yellow", "magenta", "cyan", "orange", "violet"]


@pytest.fixture(scope="module")
def world():
    scene, gid = spheres_scene()
    train, test = orbit(32, 4.0, 0.0), orbit(5, 3.5, 0.3, prefix="t")
    # the simulated models' ground truth of a view is rendered once for every engine and query here
    oracle = CachedOracle(GroundTruthOracle(scene, torch.as_tensor(gid), backend="torch"))
    gt_train = oracle.id_maps(train)
    masks = [
        simulate_instance_masks(g, seed=0, view_key=n) for g, n in zip(gt_train, train.names, strict=True)
    ]
    field = labels_field(lift_masks(scene, train, masks, backend="torch"), sharpness=10.0)
    instances = [{"id": 1, "name": "ground", "category": "floor", "kind": "room", "color": [0.5] * 3}]
    prompts = {}
    for k, nm in enumerate(NAMES):
        instances.append(
            {"id": k + 2, "name": f"{nm}_ball", "category": "ball", "kind": "object", "color": COLORS[k]}
        )
        prompts[f"{nm}_ball"] = {"explicit": [f"the {nm} ball"], "implicit": [f"the {nm} thing to throw"]}
    return scene, gid, train, test, oracle, field, instances, prompts


def _engine(world, **cfg):
    scene, _, train, _, oracle, field, *_ = world
    return QueryEngine(
        scene,
        field,
        train,
        cfg=QueryConfig(render_max_side=128, n_cluster=12, **cfg),
        backend="torch",
        ground_truth=oracle,
    )


def _iou3d(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def _iou2d(world, eng, mask3d: np.ndarray, target: int) -> float:
    """Mean IoU of the mask's renderings on the held-out views against the ground-truth masks."""
    from realm.eval._runner import render_mask

    test, oracle = world[3], world[4]
    gt = oracle.id_maps(test) == target
    pred = render_mask(eng, mask3d, test)
    return float(
        np.mean([(p & g).sum() / max(1, (p | g).sum()) for p, g in zip(pred, gt, strict=True) if g.any()])
    )


def test_lmseg_at_p0_names_the_right_instance_in_every_view_that_sees_it(world):
    scene, gid, train, _, oracle, field, instances, prompts = world
    eng = _engine(world)
    # p = 0 and no malformed replies: a grounder that never errs (it still jitters the box); no
    # segmenter leakage either: a leak from a crescent-shaped, mostly hidden ball into the ball in front
    # of it names the front ball (tests/agent/test_lmseg_synth.py runs the default error model)
    grounder = make_simulated_grounder("sim:p=0,malformed_rate=0", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim:leak_rate=0")
    labels = field.gaussian_labels().numpy()
    rv = eng.render_views(train[list(range(0, 32, 4))], list(range(0, 32, 4)))
    sims = eng.view_contexts(rv)
    for target in (3, 8):  # green ball, and one of the two touching balls
        want = np.bincount(labels[gid == target]).argmax()  # the field's id of that ball
        query = prompts[instances[target - 1]["name"]]["explicit"][0]
        checked, agree, exact = 0, 0, 0
        for i in range(len(rv.images)):
            if (sims[i].gt_ids == target).sum() < 60:
                continue
            # with the true id map, LMSeg names the target in every view that sees it
            r = lmseg(
                rv.cameras.names[i], rv.images[i], sims[i].gt_ids, query, grounder, seg, context=sims[i]
            )
            assert r.grounding.extra.get("simulated") is True
            exact += r.target_id == target
            # with the trained field's id map it names the field's id for that ball in most views
            r = lmseg(rv.cameras.names[i], rv.images[i], rv.id_maps[i], query, grounder, seg, context=sims[i])
            agree += r.target_id == want
            checked += 1
        assert checked >= 3 and exact == checked and agree >= 0.7 * checked, (
            target,
            exact,
            agree,
            checked,
        )


def test_query_finds_every_object_at_p0_and_refines(world):
    scene, gid, *_, instances, prompts = world
    eng = _engine(world)
    grounder = make_simulated_grounder("sim:p=0", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")
    for k, nm in enumerate(NAMES):
        for kind in ("explicit", "implicit"):
            r = eng.run(prompts[f"{nm}_ball"][kind][0], grounder, seg)
            assert r.found, r.message
            iou, coarse = _iou2d(world, eng, r.mask3d, k + 2), _iou2d(world, eng, r.coarse_mask3d, k + 2)
            assert iou > 0.7, (nm, kind, iou, coarse)
            assert r.timings["ours_total"] > 0 and r.timings["mllm_total"] >= 0
    # candidate views are cached: the second query did not re-render them
    assert len(eng._global) == 1


def test_global_voting_beats_a_single_view_at_p03(world):
    scene, gid, *_, instances, prompts = world
    grounder = make_simulated_grounder("sim:p=0.3,seed=2", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")
    full, single = _engine(world), _engine(world, use_global=False, use_local=False)
    ious_full, ious_single = [], []
    for k, nm in enumerate(NAMES):
        for q in prompts[f"{nm}_ball"].values():
            ious_full.append(_iou2d(world, full, full.run(q[0], grounder, seg).mask3d, k + 2))
            ious_single.append(_iou2d(world, single, single.run(q[0], grounder, seg).mask3d, k + 2))
    print("p=0.3 rendered mIoU: full", np.mean(ious_full), "single view", np.mean(ious_single))
    assert np.mean(ious_full) > 0.8
    assert np.mean(ious_full) > np.mean(ious_single) + 0.05, (np.mean(ious_full), np.mean(ious_single))


def test_unknown_query_is_not_found_not_an_error(world):
    *_, instances, prompts = world
    eng = _engine(world)
    r = eng.run(
        "the piano",
        make_simulated_grounder("sim:p=0", instances=instances, prompts=prompts),
        make_simulated_segmenter("sim"),
    )
    assert not r.found and "not found" in r.message and not r.mask3d.any()
    assert r.to_json()["found"] is False


def test_ablation_switches_run(world):
    scene, gid, *_, instances, prompts = world
    grounder = make_simulated_grounder("sim:p=0", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")
    for cfg in (
        dict(view_sampling="random"),
        dict(topk_ids=False),
        dict(n_global=2),
        dict(steps=0),
        dict(use_local=False),
    ):
        r = _engine(world, **cfg).run("the blue ball", grounder, seg)
        assert r.found and _iou2d(world, _engine(world), r.mask3d, 4) > 0.7, cfg


def test_verification_resolves_a_tied_vote(world):
    from realm.agent._single import undecided

    """A 1-1 tie between the right id and a wrong one: close-ups around both candidates are asked
    again, and their answers (a close-up of the wrong ball shows the right one only when it is near,
    one of the right ball shows it large) make the right id win."""
    from collections import Counter

    scene, gid, *_, instances, prompts = world
    eng = _engine(world)
    grounder = make_simulated_grounder("sim:p=0,malformed_rate=0", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")
    labels = eng.labels.numpy()
    right = int(np.bincount(labels[gid == 4]).argmax())  # the field's id of the blue ball
    wrong = int(np.bincount(labels[gid == 7]).argmax())  # ... and of the cyan one
    votes, scores = Counter({right: 1, wrong: 1}), {right: 0.5, wrong: 1.0}  # the wrong id wins the tie
    assert undecided(votes, eng.cfg)
    from realm.agent._query import QueryRun, no_stage
    from realm.agent._single import verify_stage
    from realm.agent._timing import StageTimer

    q = QueryRun("the blue ball", eng.cfg, grounder, seg, no_stage, StageTimer(eng.clock))
    answers = verify_stage(eng, q, votes, scores, eng.candidate_views())
    t = q.timer.seconds
    assert len(answers) == 2 * eng.cfg.verify_views
    assert len({a.view for a in answers}) == len(answers)  # unique names: independent simulated errors
    assert votes[right] >= 1 + eng.cfg.verify_views and votes[right] > votes[wrong], votes
    assert t["mllm_verify"] >= 0 and "ours_verify_views" in t
    # a clear vote, or a single candidate, is not verified
    assert not undecided(Counter({right: 1}), eng.cfg)
    assert not undecided(Counter({right: 3, wrong: 1}), eng.cfg)
    assert not undecided(Counter({right: 1, wrong: 1}), _engine(world, verify_margin=0).cfg)


def test_fallback_views_find_what_no_global_view_grounds(world):
    """When every global view's answer is unusable, the next representatives are asked before the
    query ends as not found (fallback_views = 0: it ends there)."""
    import time

    from realm.sim import SimulatedGrounder

    *_, instances, prompts = world
    seg = make_simulated_segmenter("sim")

    class Blinded(SimulatedGrounder):
        blind: frozenset[str] = frozenset()

        def ground(self, image, query, *, context=None):
            if context is not None and context.key in self.blind:
                return self._not_found("", "no usable reply (blinded by the test)", time.perf_counter())
            return super().ground(image, query, context=context)

    grounder = Blinded(instances, prompts, p=0.0, seed=0)
    ref = _engine(world, n_global=4).run("the blue ball", grounder, seg)
    assert ref.found and len(ref.global_views) == 4
    grounder.blind = frozenset(ref.global_views)
    gone = _engine(world, n_global=4, fallback_views=0).run("the blue ball", grounder, seg)
    assert not gone.found and "no global view grounded" in gone.message
    eng = _engine(world, n_global=4, fallback_views=5)
    r = eng.run("the blue ball", grounder, seg)
    assert r.found and r.target_id == ref.target_id, r.votes
    assert r.global_views[:4] == ref.global_views and len(r.global_views) == 4 + 5
    assert len(set(r.global_views)) == 9 and len(r.global_answers) == 9
    # asked speculatively in the global round (every global reply in and none grounded)
    assert r.accounting["stages"]["fallback"]["mllm_calls"] == 5
    assert _iou2d(world, eng, r.mask3d, 4) > 0.7
    # a query no view at all can ground still ends as not found, after the fallback views
    grounder.blind = frozenset(eng.candidate_views().cameras.names)
    r = eng.run("the blue ball", grounder, seg)
    assert not r.found and len(r.global_views) == 9


def test_band_around_the_masks_stops_tight_masks_eroding_the_object(world):
    """Local masks one pixel too tight: with every pixel in the L1 the refinement switches edge
    Gaussians off and the rendered IoU drops; with the ignored band it keeps the coarse object."""
    from scipy.ndimage import binary_erosion

    *_, oracle, field, instances, prompts = world
    target_gt = 4  # the blue ball
    base = _engine(world)
    labels = base.labels.numpy()
    target = int(np.bincount(labels[world[1] == target_gt]).argmax())
    coarse = labels == target
    cand = base.candidate_views()
    seen = [i for i, m in enumerate(cand.id_maps) if (m == target).sum() >= 30][:6]
    cams = cand.cameras[seen]
    gt = oracle.id_maps(cams) == target_gt
    tight = [binary_erosion(g, iterations=1) for g in gt]
    regions = [cand.id_maps[i] == target for i in seen]
    assert len(seen) >= 3
    res = {}
    for band in (0, 2):
        eng = _engine(world, refine_ignore_px=band, refine_confidence=1.0)
        res[band] = eng.refine(coarse, cams, tight, regions, target_id=target)
    c_iou = _iou2d(world, base, coarse, target_gt)
    iou = {b: _iou2d(world, base, m, target_gt) for b, m in res.items()}
    off = {b: int((coarse & ~m).sum()) for b, m in res.items()}
    print("edge Gaussians off", off, "rendered IoU", iou, "coarse", c_iou)
    assert off[0] > 2 * max(off[2], 1) and iou[0] < c_iou - 0.02, (off, iou, c_iou)
    assert iou[2] > iou[0] + 0.02 and iou[2] >= c_iou - 0.02, (iou, c_iou)


def test_verification_folded_into_the_local_round_keeps_the_target(world):
    """A close vote (every vote is close at verify_margin = 100): with the close-ups asked in the local
    round the target, votes, close-up answers and 3D mask equal verification as a round of its own, in
    fewer sequential rounds; result.json's accounting adds up (calls = sum over rounds and stages)."""
    import json

    *_, instances, prompts = world
    grounder = make_simulated_grounder("sim:p=0.5", instances=instances, prompts=prompts)
    seg = make_simulated_segmenter("sim")
    out = {}
    for fold in (False, True):
        eng = _engine(world, verify_margin=100, fold_verification=fold)
        out[fold] = eng.run("the red ball", grounder, seg)
    a, b = out[False], out[True]
    assert a.verify_answers, a.votes  # the vote was close: verification ran
    assert b.target_id == a.target_id and b.votes == a.votes

    def answers(r):
        return [{k: v for k, v in x.summary().items() if k != "timings_s"} for x in r.verify_answers]

    assert answers(b) == answers(a)
    if a.target_id is not None and b.local_views:
        assert np.array_equal(a.mask3d, b.mask3d)
        assert b.accounting["mllm_rounds"] < a.accounting["mllm_rounds"]
    for r in (a, b):
        acc = json.loads(json.dumps(r.to_json()))["accounting"]
        assert acc["mllm_calls"] == sum(st["mllm_calls"] for st in acc["stages"].values())
        assert acc["mllm_rounds"] == len(acc["mllm_round_s"]) >= 1
        asked = len(r.global_answers) + len(r.verify_answers) + len(r.local_answers)
        assert acc["mllm_calls"] >= asked


def test_local_views_rendered_during_the_round_leave_the_result_unchanged(world):
    """With the next stage's views rendered while the round is in flight (prepare_next) the target, votes,
    answers and 3D mask equal those rendered after the round; the leader's local views were taken from the
    preparation thread (a wrong guess would have been rendered again), and its seconds are booked apart."""
    *_, instances, prompts = world
    seg = make_simulated_segmenter("sim")

    def summary(r):
        keys = ("global_answers", "verify_answers", "local_answers")
        drop = {"timings_s"}
        return {k: [{f: v for f, v in a.items() if f not in drop} for a in r.to_json()[k]] for k in keys}

    hits = 0
    for text, extra in (("the red ball", {}), ("the cyan ball", dict(verify_margin=100))):
        grounder = make_simulated_grounder("sim:p=0.3", instances=instances, prompts=prompts)
        out = {on: _engine(world, prepare_next=on, **extra).run(text, grounder, seg) for on in (False, True)}
        a, b = out[False], out[True]
        assert a.found and b.target_id == a.target_id and b.votes == a.votes, (a.votes, b.votes)
        assert np.array_equal(a.mask3d, b.mask3d) and np.array_equal(a.coarse_mask3d, b.coarse_mask3d)
        assert summary(a) == summary(b) and a.local_views == b.local_views
        assert "prep_used" not in a.timings and "prep_discarded" not in a.timings
        hits += b.timings.get("prep_used", 0.0) > 0
        assert b.timings["ours_total"] <= b.timings["total"]
    assert hits >= 1  # at least one query's local views came from the preparation thread
