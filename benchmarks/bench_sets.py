"""Set queries end to end: several targets and absent objects through the agent (3D), SIMULATED models.

The accuracy suite's quick scene ("standard", small preset; its identity field built from SIMULATED
masks, both reused from OUT when already there), every query of its ``queries.json`` (every instance
of a category, each look-alike pair, "the X and the Y", absent categories) asked with
``Agent.query(text, targets="many")`` (set voting, realm.agent._sets) and scored on the held-out
views by realm.eval (union-mask IoU, per-target IoU, target-set precision / recall, absent queries
answered "not found"). The grounder and segmenter are realm.sim's EVALUATION TOOLS reading ground truth
(docs/SIMULATED_MODELS.md); the numbers say how the 3D set vote copes with 2D answers of a known error
profile, not how any real model does.

CPU:
    python benchmarks/bench_sets.py                     # p = 0.3, absent_answer_rate 0.1
    python benchmarks/bench_sets.py --p 0 0.3 --out bench_out
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench_out", help="the accuracy suite's folder (scene + field reused)")
    ap.add_argument("--p", type=float, nargs="+", default=[0.3])
    ap.add_argument("--absent-answer-rate", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()

    import torch

    from realm.agent import Agent
    from realm.bench import AccuracyConfig
    from realm.bench._accuracy import field_to_gt, load_dataset, prepare_scene
    from realm.eval._runner import evaluate_set_queries
    from realm.sim import load_ground_truth

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    cfg = AccuracyConfig.quick()
    info = prepare_scene("standard", cfg, Path(a.out), device=a.device, backend="auto", log=print)
    ds = load_dataset(info, cfg, Path(a.out))
    gt = load_ground_truth(info.scene_dir)
    queries = gt.set_queries
    covered = set(field_to_gt(info.field_dir, info.scene_dir).values())
    in_field = {i.name for i in gt.instances if i.id in covered}
    missing = sorted(i.name for i in gt.objects if i.name not in in_field)
    print(
        f"scene {info.name}: {info.num_objects} objects, {info.num_gaussians} Gaussians, "
        f"{info.num_test_views} test views; {len(queries)} set queries; SIMULATED models"
    )
    print(f"objects without an identity-field id (no method can find them): {missing or 'none'}")
    rows = []
    for p in a.p:
        spec = f"sim:p={p},absent_answer_rate={a.absent_answer_rate},seed={a.seed}"
        agent = Agent(
            info.scene_dir,
            info.field_dir,
            grounder=spec,
            segmenter=f"sim:seed={a.seed}",
            cfg=cfg.query,
            device=a.device,
        )
        t0 = time.perf_counter()
        run = evaluate_set_queries(agent, ds, queries, cfg=cfg.query)
        wall = time.perf_counter() - t0
        groups = ("category", "lookalike", "pair", "absent", "all present", "present, targets in field")
        for typ in groups:
            recs = [
                r
                for r in run.records
                if (r["type"] == typ)
                or (typ.startswith("all present") and r["type"] != "absent")
                or (typ.startswith("present, ") and r["type"] != "absent" and set(r["targets"]) <= in_field)
            ]
            if not recs:
                continue
            ious = [v for r in recs for v in r["per_target_iou"].values()]
            rows.append(
                (
                    p,
                    typ,
                    len(recs),
                    np.mean([r["union_iou"] for r in recs]) if typ != "absent" else np.nan,
                    np.mean(ious) if ious else np.nan,
                    np.mean([r["precision"] for r in recs]) if typ != "absent" else np.nan,
                    np.mean([r["recall"] for r in recs]) if typ != "absent" else np.nan,
                    np.mean([r["said_absent"] for r in recs]),
                    np.mean([r["timings"].get("total", 0.0) for r in recs]),
                )
            )
        print(f"p={p}: {len(queries)} queries in {wall:.0f} s")

    def f(v: float) -> str:
        return "-" if np.isnan(v) else f"{100 * v:.1f}"

    print(f"\nabsent_answer_rate {a.absent_answer_rate}; seed {a.seed}; CPU, {a.threads} thread(s)\n")
    print(
        "| p | type | queries | mIoU (union) | per-target mIoU | precision | recall | said not found | s/query |"
    )
    print("| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p, typ, n, miou, tmiou, prec, rec, nf, s in rows:
        print(f"| {p:g} | {typ} | {n} | {f(miou)} | {f(tmiou)} | {f(prec)} | {f(rec)} | {f(nf)} | {s:.2f} |")


if __name__ == "__main__":
    main()
