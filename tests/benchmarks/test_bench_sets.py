"""benchmarks/bench_sets.py's tables: rows per query type, the present / in-field rows, the all-scenes
table over every query, the suite switch (plain records, no scene is built)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _bench_sets():
    spec = importlib.util.spec_from_file_location("_bench_sets_under_test", BENCH / "bench_sets.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rec(typ: str, iou: float, *, scene: str, in_field: bool = True, said_absent: bool = False) -> dict:
    targets = [] if typ == "absent" else ["a", "b"]
    return {
        "scene": scene,
        "p": 0.3,
        "type": typ,
        "targets": targets,
        "in_field": in_field,
        "union_iou": iou,
        "per_target_iou": {t: iou for t in targets},
        "precision": 1.0,
        "recall": 1.0 if in_field else 0.5,
        "said_absent": said_absent,
        "timings": {"total": 2.0},
    }


def test_rows_group_queries_and_pool_scenes():
    b = _bench_sets()
    recs = [
        _rec("category", 0.9, scene="s1"),
        _rec("pair", 0.5, scene="s1", in_field=False),
        _rec("absent", 0.0, scene="s1", said_absent=True),
        _rec("category", 0.7, scene="s2"),
        _rec("absent", 0.0, scene="s2", said_absent=False),
    ]
    rows = {r["type"]: r for r in b.table_rows(recs)}
    assert list(rows) == ["category", "pair", "absent", "all present", "present, targets in field"]
    assert rows["category"]["queries"] == 2 and rows["category"]["miou"] == pytest.approx(0.8)
    assert rows["all present"]["miou"] == pytest.approx(0.7) and rows["all present"][
        "recall"
    ] == pytest.approx(5 / 6)
    assert rows["present, targets in field"]["queries"] == 2
    assert rows["absent"]["said_not_found"] == 0.5 and math.isnan(rows["absent"]["miou"])
    table = b.markdown(b.table_rows(recs))
    assert "| 0.3 | absent | 2 | - | - | - | - | 50.0 | 2.00 |" in table
    assert "| 0.3 | all present | 3 | 70.0 | 70.0 | 100.0 | 83.3 | 0.0 | 2.00 |" in table


def test_suite_switch_picks_the_accuracy_suites_scenes():
    b = _bench_sets()
    quick = b.suite_config("quick", scenes=None, train_views=0, test_views=0, steps=0)
    full = b.suite_config("full", scenes=None, train_views=0, test_views=0, steps=0)
    assert quick.scenes == ("standard",) and quick.preset == "small"
    assert full.scenes == ("easy", "cluttered", "lookalikes", "small-objects") and full.preset == "default"
    assert full.query.steps == 50 and full.field_max_side == 320 and not full.mask_options
    small = b.suite_config("full", scenes=["easy"], train_views=12, test_views=2, steps=5)
    assert (small.scenes, small.train_views, small.test_views, small.query.steps) == (
        ("easy",),
        12,
        2,
        5,
    )


def test_set_options_override_set_config_fields_or_fail_in_one_line():
    from realm.agent import SetConfig
    from realm.errors import ConfigError

    b = _bench_sets()
    assert b.set_config([]) == SetConfig()
    cfg = b.set_config(["verify_views=2", "shown_share=0"])
    assert (cfg.verify_views, cfg.shown_share, cfg.vote_share) == (2, 0.0, SetConfig().vote_share)
    for bad, why in (
        (["verify_views=x"], "not a valid int"),
        (["nope=1"], "unknown key 'nope'"),
        (["verify_views"], "is not key=value"),
        (["min_votes=1", "min_votes=2"], "given twice"),
    ):
        with pytest.raises(ConfigError, match=why):
            b.set_config(bad)
