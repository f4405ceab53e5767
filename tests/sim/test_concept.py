"""The SIMULATED concept segmenter (an evaluation tool reading ground truth): what a phrase means, the
seeded miss / false-positive / mask error model, determinism, the spec and the factory."""

from __future__ import annotations

import numpy as np
import pytest
from test_models import INSTANCES, PROMPTS, room  # noqa: F401  (tests/sim is on sys.path)

from realm.errors import ConfigError, ModelError
from realm.models import build_segmenter, is_simulated
from realm.models._concept import ConceptSegmenter, answers_concepts
from realm.models._types import BoxSegmenter
from realm.sim import SimConceptConfig, SimulatedConceptSegmenter, SimView, make_simulated_concept_segmenter

SETS = [
    {"text": "all the mugs", "kind": "explicit", "type": "category", "targets": ["blue mug", "red mug"]},
    {"text": "what could I drink from?", "kind": "implicit", "type": "category", "targets": ["red mug"]},
    {"text": "the candle", "kind": "explicit", "type": "absent", "targets": []},
]
GT = room()
EXACT = SimConceptConfig(miss_rate=0.0, false_positive_rate=0.0)


def _seg(cfg: SimConceptConfig = EXACT, seed: int = 0) -> SimulatedConceptSegmenter:
    return SimulatedConceptSegmenter(INSTANCES, PROMPTS, set_queries=SETS, seed=seed, cfg=cfg)


def _view(key: str = "v0") -> SimView:
    return SimView(key=key, gt_ids=GT)


def _iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_is_a_simulated_concept_and_box_segmenter():
    seg = _seg()
    assert isinstance(seg, ConceptSegmenter) and isinstance(seg, BoxSegmenter) and answers_concepts(seg)
    assert is_simulated(seg) and seg.name.startswith("simulated-concept-segmenter")


def test_explicit_phrases_names_and_sets_resolve_implicit_ones_do_not():
    seg = _seg()
    assert seg.meaning("The  Red MUG") == (3,) and seg.meaning("green book") == (5,)  # prompt, then name
    assert seg.meaning("all the mugs") == (3, 4) and seg.meaning("the candle") == ()
    assert (
        seg.meaning("something red to drink coffee from") == ()
        and seg.meaning("what could I drink from?") == ()
    )


def test_without_errors_every_visible_meant_instance_comes_back_with_its_mask():
    seg = _seg()
    a = seg.segment_concept(None, "all the mugs", context=_view())
    assert [round(i.score, 3) >= 0.6 for i in a.instances] == [True, True] and a.extra["simulated"]
    got = {int(np.bincount(GT[i.mask]).argmax()) for i in a.instances}
    assert got == {3, 4}
    for inst in a.instances:
        k = int(np.bincount(GT[inst.mask]).argmax())
        assert _iou(inst.mask, GT == k) > 0.7  # the simulated SAM's boundary noise, no more
        ys, xs = np.nonzero(inst.mask)
        assert inst.box_xyxy == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)  # the mask's tight box
    assert not seg.segment_concept(None, "the tiny cup", context=_view()).found  # 16 px: under 40
    assert not seg.segment_concept(None, "where do the flowers go?", context=_view()).found


def test_answers_are_a_pure_function_of_seed_view_and_phrase():
    seg = _seg(SimConceptConfig())
    a = seg.segment_concept(None, "the red mug", context=_view("k"))
    seg.segment_concept(None, "the blue mug", context=_view("j"))
    b = seg.segment_concept(None, " the RED mug ", context=_view("k"))
    assert [i.score for i in a.instances] == [i.score for i in b.instances]
    assert all((x.mask == y.mask).all() for x, y in zip(a.instances, b.instances, strict=True))
    other = [
        _seg(SimConceptConfig(), seed=s).segment_concept(None, "the red mug", context=_view("k"))
        for s in range(6)
    ]
    assert len({tuple(round(i.score, 6) for i in o.instances) for o in other}) > 1


def test_miss_and_false_positive_rates_are_respected():
    seg = _seg(SimConceptConfig(miss_rate=0.3, false_positive_rate=0.2))
    n, hits, fps, fp_mug = 400, 0, 0, 0
    for k in range(n):
        a = seg.segment_concept(None, "the red mug", context=_view(f"v{k}"))
        ids = [int(np.bincount(GT[i.mask]).argmax()) for i in a.instances]
        hits += 3 in ids
        fps += sum(i != 3 for i in ids)
        fp_mug += 4 in ids  # the look-alike is the false positive of choice
        assert [i.score for i in a.instances] == sorted((i.score for i in a.instances), reverse=True)
        for inst, i in zip(a.instances, ids, strict=True):
            assert (inst.score >= 0.6) == (i == 3)
    assert abs(hits / n - 0.7) < 0.07 and abs(fps / n - 0.2) < 0.06 and fp_mug == fps
    all_fp = _seg(SimConceptConfig(miss_rate=1.0, false_positive_rate=1.0))
    assert len(all_fp.segment_concept(None, "the green book", context=_view()).instances) == 1


def test_errors_and_the_spec():
    seg = _seg()
    with pytest.raises(ModelError, match="needs ground truth"):
        seg.segment_concept(None, "the red mug")
    with pytest.raises(ConfigError):
        seg.segment_concept(np.zeros((5, 5, 3), np.uint8), "the red mug", context=_view())
    with pytest.raises(ConfigError, match="miss_rate"):
        SimConceptConfig(miss_rate=2.0)
    s = make_simulated_concept_segmenter(
        "sim-concept:seed=3,miss_rate=0,leak_rate=0.5", instances=INSTANCES, prompts=PROMPTS
    )
    assert s.seed == 3 and s.concept_cfg.miss_rate == 0.0 and s.cfg.leak_rate == 0.5
    with pytest.raises(ConfigError, match="unknown key 'p'"):
        make_simulated_concept_segmenter("sim-concept:p=0.1", instances=INSTANCES, prompts=PROMPTS)


def test_the_factory_binds_it_to_the_scene_tables():
    from types import SimpleNamespace

    truth = SimpleNamespace(instances=INSTANCES, prompts=PROMPTS, set_queries=SETS)
    seg = build_segmenter("sim-concept:false_positive_rate=0", ground_truth=truth)
    assert isinstance(seg, SimulatedConceptSegmenter) and seg.meaning("all the mugs") == (3, 4)
    with pytest.raises(ConfigError, match="needs a synthetic scene's ground truth"):
        build_segmenter("sim-concept")
