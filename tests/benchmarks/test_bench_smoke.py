"""Smoke tests of the GPU benchmark scripts in their tiny CPU mode (--quick), and of the scene resampler."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _load(name: str) -> ModuleType:
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))  # the scripts import their sibling _bigscene
    if name.startswith("_"):
        return importlib.import_module(name)
    spec = importlib.util.spec_from_file_location(f"_smoke_{name}", BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _table_rows(text: str, title: str) -> dict[str, list[str]]:
    """Rows (first cell -> other cells) of the Markdown table printed under ``title``."""
    block = text.split(f"\n{title}\n", 1)[1]
    rows = {}
    for line in block.splitlines()[3:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def _num(cell: str) -> float:
    return float(re.match(r"\**(-?[0-9.]+)", cell).group(1))


def test_bench_field_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bench = _load("bench_field")
    out = tmp_path / "field.json"
    assert bench.main(["--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["gaussians"] == 5000 and r["train_views"] == 12 and r["lift_config"]["max_side"] > 0
    assert r["device"].startswith("cpu")

    rows = _table_rows(text, "identity-field build")
    for stage in (
        "masks (simulated)",
        "lifting (blend weights per mask, matching, labels)",
        "quality (held-out renders + IoU + purity)",
    ):
        t = _num(rows[stage][0])
        assert math.isfinite(t) and t > 0, (stage, t)
        assert t == pytest.approx(r["stages_s"][stage], abs=1e-3)
    total = _num(rows["**build total (all stages above but quality)**"][0])
    parts = [v for k, v in r["stages_s"].items() if not k.startswith("quality")]
    assert total == pytest.approx(sum(parts), abs=3e-3) and len(parts) >= 2

    q = r["quality"]
    assert q["held_out_views"] == 3
    for v in [q["best_match_iou_mean_all"], q["label_purity"], *q["best_match_iou_per_instance"].values()]:
        assert 0.0 <= v <= 1.0
    assert q["objects_seen"] >= 1 and 0.0 <= q["best_match_iou_mean_objects"] <= 1.0
    assert r["associated_ids"] >= 1
    m = re.search(r"held-out best-match IoU \(mean over GT instances, 3 views\): ([0-9.]+)", text)
    assert m and float(m.group(1)) == pytest.approx(q["best_match_iou_mean_all"], abs=1e-4)


def test_perfect_masks_are_the_gt_partition_renumbered() -> None:
    bench = _load("bench_field")
    args = bench.parse_args(["--quick", "--masks", "perfect"])
    gt = np.zeros((20, 30), np.int32)
    gt[2:9, 3:12], gt[10:18, 5:25], gt[0:4, 20:30] = 3, 7, 12
    a, b = bench._masks(gt, args, "view_a"), bench._masks(gt, args, "view_b")
    for m in (a, b):
        assert set(np.unique(m[gt > 0])) <= set(range(1, 13)) and (m[gt == 0] == 0).all()
        pairs = set(zip(gt.ravel().tolist(), m.ravel().tolist(), strict=True))
        assert len(pairs) == len(np.unique(gt)) == len(np.unique(m))  # one-to-one
    assert np.array_equal(a, bench._masks(gt, args, "view_a"))  # deterministic per view


def test_bench_query_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bench = _load("bench_query")
    out = tmp_path / "query.json"
    assert bench.main(["--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    (r,) = json.loads(out.read_text())
    assert r["gaussians"] == 5000 and r["device"].startswith("cpu")
    assert "SIMULATED" in text
    assert len(r["warm"]) == 2 and r["first"] is None

    for run in [r["cold"], *r["warm"]]:
        t = run["timings"]
        assert all(math.isfinite(v) and v >= 0 for v in t.values()), t
        assert t["total"] > 0 and 0 < t["ours_total"] <= t["total"]
        mllm = sum(v for k, v in t.items() if k.startswith("mllm_") and k != "mllm_total")
        sam = sum(v for k, v in t.items() if k.startswith("sam_") and k != "sam_total")
        oracle = t.get("oracle_gt", 0.0)  # ground truth for the simulated models: not realm's time
        assert t["ours_total"] == pytest.approx(t["total"] - mllm - sam - oracle, abs=1e-9)
        assert t["wall"] >= t["total"] - 1e-6
        assert 0 < t["sim_oracle_global"] and t["oracle_gt"] == pytest.approx(
            t["sim_oracle"], rel=0.5, abs=0.05
        )
        assert t["sim_oracle"] == pytest.approx(
            t["sim_oracle_global"] + t.get("sim_oracle_local", 0.0) + t.get("sim_oracle_other", 0.0)
        )
    # the cold query pays for K-means and the candidate renders; a warm one only for its own views
    cold_g = r["cold"]["timings"]["ours_global_views"]  # the engine keeps oracle time out of ours_*
    warm_g = [w["timings"]["ours_global_views"] for w in r["warm"]]
    assert all(0 <= w < cold_g for w in warm_g), (cold_g, warm_g)

    rows = _table_rows(text, "seconds per query")
    for key in (
        "total",
        "**ours_total** (as QueryEngine reports it)",
        "total - MLLM - SAM - oracle (cross-check of ours_total)",
    ):
        cold = _num(rows[key][1])
        assert math.isfinite(cold) and cold > 0
        warm = _num(rows[key][2])
        assert math.isfinite(warm) and warm > 0
    assert _num(rows["total"][1]) == pytest.approx(r["cold"]["timings"]["total"], abs=1e-4)


def test_resample_keeps_surfels_and_ids() -> None:
    bigscene = _load("_bigscene")
    from realm.scene import GaussianScene

    g = torch.Generator().manual_seed(0)
    n = 200
    q = torch.randn(n, 4, generator=g)
    ls = torch.log(torch.tensor([0.05, 0.02, 0.001])).repeat(n, 1)  # thin along local z
    ids = torch.arange(n) % 7 + 1
    scene = GaussianScene(
        means=torch.randn(n, 3, generator=g),
        quats=q,
        log_scales=ls,
        opacity_logits=torch.zeros(n),
        sh=torch.zeros(n, 1, 3),
        attributes={"instance_id": ids},
    )
    dense = bigscene.resample_gaussians(scene, 50 * n, seed=1)
    assert dense.num_gaussians == 50 * n
    src = torch.arange(50 * n) % n
    assert torch.equal(dense.attributes["instance_id"], ids[src])
    # copies are shrunk by sqrt(N / target) along the tangent axes only
    f = math.sqrt(1 / 50)
    assert torch.allclose(dense.scales[:, :2], scene.scales[src, :2] * f, rtol=1e-5)
    assert torch.allclose(dense.scales[:, 2], scene.scales[src, 2], rtol=1e-5)
    # offsets lie in each surfel's tangent plane, and the mixture keeps the surfel's spread
    from realm.render._projection import quat_to_rotmat

    rot = quat_to_rotmat(scene.quats)[src]
    local = torch.einsum("tji,tj->ti", rot, dense.means - scene.means[src])  # R^T offset
    assert local[:, 2].abs().max() < 1e-5
    spread = local[:, :2].pow(2).mean(0) + (f * scene.scales[0, :2]) ** 2
    np.testing.assert_allclose(spread.sqrt().numpy(), scene.scales[0, :2].numpy(), rtol=0.05)
    # thinning: a subset with grown tangent scales
    thin = bigscene.resample_gaussians(scene, n // 4, seed=1)
    assert thin.num_gaussians == n // 4
    assert torch.allclose(thin.scales[:, 0], torch.full((n // 4,), 0.05 * 2.0), rtol=1e-5)
    assert torch.allclose(thin.scales[:, 2], torch.full((n // 4,), 0.001), rtol=1e-5)


def test_density_reference_is_the_dense_scenes_own_truth() -> None:
    """With ``--reference own`` a perfect labelling of the resampled scene scores 1.0 on the held-out
    views (its own ground truth), while the 1x scene's maps, which the resampling's moved boundaries no
    longer fit, score it below 1; ``--reference base`` keeps the 1x maps and masks."""
    bench = _load("bench_density")
    from realm.field import LiftConfig, Lifting, best_match_iou, labels_field

    args = bench.parse_args(["--views", "3", "--test-views", "2", "--threads", "1"])
    big = bench.base_scene(args, torch.device("cpu"))
    gt_train = bench.render_gt_maps(big.scene, big.train)
    gt_test = bench.render_gt_maps(big.scene, big.test)
    small = big.train.fit_max_side(LiftConfig().max_side)
    base_gt = (gt_train, gt_test, bench.simulated_masks(big, gt_train, small, args.seed))
    dense = bench.resample_gaussians(big.scene, 3 * big.scene.num_gaussians, seed=0)
    own = bench.reference_maps(big, dense, base_gt, small, args)
    assert len(own[0]) == len(own[2]) == 3 and len(own[1]) == 2
    assert not all(np.array_equal(a, b) for a, b in zip(own[1], gt_test, strict=True))
    ids = dense.attributes["instance_id"].numpy()
    perfect = labels_field(Lifting([], int(ids.max()), ids.astype(np.int64), []), sharpness=10)
    pred = list(perfect.render_ids(dense, big.test).numpy())

    def iou(gt):
        return float(np.mean(list(best_match_iou(pred, gt).values())))

    assert iou(own[1]) == pytest.approx(1.0)
    assert iou(gt_test) < 0.99
    base = bench.reference_maps(big, dense, base_gt, small, bench.parse_args(["--reference", "base"]))
    assert base is base_gt
    assert bench.reference_maps(big, big.scene, base_gt, small, args) is base_gt


def test_latency_stage_profile_takes_medians_per_stage_and_keeps_the_rest() -> None:
    """``bench_latency.stage_profile``: each stage's median over the queries (0 where a query lacks it),
    its median share of the query's ours_total, and what no stage timer holds."""
    lat = _load("bench_latency")
    queries = [
        {"ours_s": 4.0, "timings": {"ours_local_views": 2.0, "ours_refine": 1.0, "refine_steps_only": 0.5}},
        {"ours_s": 2.0, "timings": {"ours_local_views": 0.5, "ours_verify_views": 1.0}},
        {"ours_s": 1.0, "timings": {"ours_local_views": 0.2, "ours_refine": 0.2}},
    ]
    prof = {k: (s, share) for k, s, share in lat.stage_profile(queries)}
    assert prof["ours_local_views"] == (0.5, 0.25)  # medians of 2 / 0.5 / 0.2 s and 50 / 25 / 20 %
    assert prof["ours_verify_views"][0] == 0.0  # one query of three ran it
    assert prof["refine_steps_only"][0] == 0.0
    # the rest: 4 - 3, 2 - 1.5, 1 - 0.4 (refine_steps_only is inside ours_refine, not counted twice)
    assert math.isclose(prof["other"][0], 0.6) and prof["ours_total"] == (2.0, 1.0)
