"""Set queries end to end: several targets and absent objects through the agent (3D), SIMULATED models.

The accuracy suite's scenes (``--suite quick``: its quick scene "standard", small preset; ``--suite
full``: the four scenes of ``realm bench accuracy`` without --quick, default preset), each with its
identity field built from SIMULATED masks (both reused from OUT when already there with the same
configuration, so this shares OUT with ``realm bench accuracy``). Every query of a scene's
``queries.json`` (every instance of a category, each look-alike pair, "the X and the Y", absent
categories) is asked with ``Agent.query(text, targets="many")`` (set voting, realm.agent._sets) and scored
on the held-out views by realm.eval (union-mask IoU, per-target IoU, target-set precision / recall,
absent queries answered "not found"). One table per scene, then one over every query of every scene.

The grounder and segmenter are realm.sim's EVALUATION TOOLS reading ground truth
(docs/SIMULATED_MODELS.md); the numbers say how the 3D set vote copes with 2D answers of a known error
profile, not how any real model does.

CPU:
    python benchmarks/bench_sets.py                     # quick scene, p = 0.3, absent_answer_rate 0.1
    python benchmarks/bench_sets.py --p 0 0.3 --out bench_out --json sets.json
GPU (the full suite; Python API only, no tyro needed):
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH \\
        python benchmarks/bench_sets.py --suite full --device cuda --out bench_full --json sets_full.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import numpy as np  # noqa: E402

GROUPS = ("category", "lookalike", "pair", "absent", "all present", "present, targets in field")
"""Rows of a table: the query types of queries.json, every present query, and the present queries whose
targets all have an identity-field id (the rest no method can answer in full on that field)."""


def suite_config(suite: str, *, scenes: list[str] | None, train_views: int, test_views: int, steps: int):
    """The accuracy suite's configuration (``AccuracyConfig.quick()`` or the full ``AccuracyConfig()``),
    with the given overrides (0 / None: the suite's own)."""
    from realm.bench import AccuracyConfig

    cfg = AccuracyConfig.quick() if suite == "quick" else AccuracyConfig()
    changes: dict[str, Any] = {}
    if scenes:
        changes["scenes"] = tuple(scenes)
    if train_views > 0:
        changes["train_views"] = train_views
    if test_views > 0:
        changes["test_views"] = test_views
    if steps > 0:
        changes["query"] = dataclasses.replace(cfg.query, steps=steps)
    return dataclasses.replace(cfg, **changes)


def in_group(rec: dict[str, Any], group: str) -> bool:
    """Whether a query record belongs to a table row (see ``GROUPS``)."""
    if group == "all present":
        return rec["type"] != "absent"
    if group == "present, targets in field":
        return rec["type"] != "absent" and rec["in_field"]
    return rec["type"] == group


def table_rows(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (p, group) with queries: means over the records (each carries its ``p`` and the
    ``in_field`` flag: all its targets have an identity-field id)."""
    rows = []
    for p in sorted({r["p"] for r in records}):
        at_p = [r for r in records if r["p"] == p]
        for group in GROUPS:
            recs = [r for r in at_p if in_group(r, group)]
            if not recs:
                continue
            present = group != "absent"
            ious = [v for r in recs for v in r["per_target_iou"].values()]

            def mean(key: str, recs=recs, present=present) -> float:
                return float(np.mean([r[key] for r in recs])) if present else float("nan")

            rows.append(
                {
                    "p": p,
                    "type": group,
                    "queries": len(recs),
                    "miou": mean("union_iou"),
                    "target_miou": float(np.mean(ious)) if ious else float("nan"),
                    "precision": mean("precision"),
                    "recall": mean("recall"),
                    "said_not_found": float(np.mean([r["said_absent"] for r in recs])),
                    "s_per_query": float(np.mean([r["timings"].get("total", 0.0) for r in recs])),
                }
            )
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    def f(v: float) -> str:
        return "-" if np.isnan(v) else f"{100 * v:.1f}"

    lines = [
        "| p | type | queries | mIoU (union) | per-target mIoU | precision | recall | said not found | s/query |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['p']:g} | {r['type']} | {r['queries']} | {f(r['miou'])} | {f(r['target_miou'])} | "
            f"{f(r['precision'])} | {f(r['recall'])} | {f(r['said_not_found'])} | {r['s_per_query']:.2f} |"
        )
    return "\n".join(lines)


def set_config(options: list[str]):
    """``SetConfig()`` with the ``KEY=VALUE`` overrides of ``--set`` (typed like each field's default)."""
    from realm.agent import SetConfig
    from realm.models._spec import key_values

    base = SetConfig()
    if not options:
        return base
    fields = {f.name: type(getattr(base, f.name)) for f in dataclasses.fields(SetConfig)}
    return dataclasses.replace(base, **key_values(",".join(options), fields, "--set"))


def run_scene(name: str, cfg, out: Path, a: argparse.Namespace) -> dict[str, Any]:
    """Prepare scene ``name`` (scene + field, reused from OUT) and run its set queries at every p."""
    from realm._util import resolve_device
    from realm.agent import Agent
    from realm.bench._accuracy import CachedOracle, field_to_gt, load_dataset, prepare_scene
    from realm.eval._runner import evaluate_set_queries
    from realm.models import build_grounder
    from realm.scene import load_scene
    from realm.sim import ground_truth_oracle, read_ground_truth

    t0 = time.perf_counter()
    info = prepare_scene(name, cfg, out, device=a.device, backend=a.backend, log=print)
    prep_s = time.perf_counter() - t0
    ds = load_dataset(info, cfg, out)
    truth = read_ground_truth(Path(info.scene_dir))
    queries = truth.set_queries[: a.max_queries] if a.max_queries > 0 else truth.set_queries
    covered = set(field_to_gt(info.field_dir, info.scene_dir).values())
    in_field = {i.name for i in truth.instances if i.id in covered}
    missing = sorted(i.name for i in truth.objects if i.name not in in_field)
    print(
        f"scene {name}: {info.num_objects} objects, {info.num_gaussians} Gaussians, {info.num_train_views} "
        f"train / {info.num_test_views} test views; {len(queries)} set queries; SIMULATED models "
        f"(scene + field {prep_s:.0f} s)"
    )
    print(
        f"scene {name}: objects without an identity-field id (no method can find them): {missing or 'none'}"
    )
    loaded = load_scene(info.scene_dir)
    gaussians = loaded.gaussians.to(resolve_device(a.device))
    oracle = ground_truth_oracle(info.scene_dir, gaussians, truth.gaussian_ids, backend=a.backend)
    agent = Agent(
        loaded,
        info.field_dir,
        grounder=f"sim:seed={a.seed}",
        segmenter=f"sim:seed={a.seed}",
        cfg=cfg.query,
        ground_truth=CachedOracle(oracle, max_views=cfg.oracle_cache_views),
        device=a.device,
        backend=a.backend,
    )
    records = []
    walls = {}
    for p in a.p:
        spec = f"sim:p={p},absent_answer_rate={a.absent_answer_rate},seed={a.seed}"
        run_agent = agent.with_models(grounder=build_grounder(spec, ground_truth=truth))
        t0 = time.perf_counter()
        run = evaluate_set_queries(run_agent, ds, queries, cfg=cfg.query, sets=a.sets)
        walls[p] = time.perf_counter() - t0
        print(f"scene {name} p={p}: {len(queries)} queries in {walls[p]:.0f} s", flush=True)
        for r in run.records:
            records.append({**r, "scene": name, "p": p, "in_field": set(r["targets"]) <= in_field})
    return {
        "scene": name,
        "num_objects": info.num_objects,
        "num_gaussians": info.num_gaussians,
        "num_train_views": info.num_train_views,
        "num_test_views": info.num_test_views,
        "objects_without_field_id": missing,
        "prepare_s": prep_s,
        "queries_s": walls,
        "records": records,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", choices=("quick", "full"), default="quick", help="the accuracy suite's scenes")
    ap.add_argument("--scenes", nargs="+", help="a subset of the suite's scenes (default: all of them)")
    ap.add_argument("--out", default="bench_out", help="the accuracy suite's folder (scenes + fields reused)")
    ap.add_argument("--json", default="", help="also write the tables and every query's record here")
    ap.add_argument("--p", type=float, nargs="+", default=[0.3])
    ap.add_argument("--absent-answer-rate", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", default="auto", help="render backend (auto: gsplat on CUDA)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--max-queries", type=int, default=0, help="at most this many queries per scene (0: all)")
    ap.add_argument("--train-views", type=int, default=0, help="training views per scene (0: the suite's)")
    ap.add_argument("--test-views", type=int, default=0, help="held-out views per scene (0: the suite's)")
    ap.add_argument("--steps", type=int, default=0, help="refinement steps per target (0: the suite's)")
    ap.add_argument(
        "--set",
        dest="set_options",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a SetConfig field (repeatable), e.g. --set verify_views=6",
    )
    a = ap.parse_args()
    a.sets = set_config(a.set_options)

    import torch

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    cfg = suite_config(
        a.suite,
        scenes=a.scenes,
        train_views=a.train_views,
        test_views=a.test_views,
        steps=a.steps,
    )
    t0 = time.perf_counter()
    scenes = [run_scene(name, cfg, Path(a.out), a) for name in cfg.scenes]
    wall = time.perf_counter() - t0
    where = (
        torch.cuda.get_device_name(a.device) if a.device.startswith("cuda") else f"CPU, {a.threads} thread(s)"
    )
    print(
        f"\nsuite {a.suite} ({cfg.preset} preset, field lifted at {cfg.field_max_side} px, {cfg.query.steps} refinement "
        f"steps); absent_answer_rate {a.absent_answer_rate}; seed {a.seed}; {where}; {wall:.0f} s in all; "
        f"SIMULATED models; {a.sets}"
    )
    tables: dict[str, list[dict[str, Any]]] = {}
    for s in scenes:
        tables[s["scene"]] = table_rows(s["records"])
        print(f"\nscene {s['scene']} (no field id: {', '.join(s['objects_without_field_id']) or 'none'})\n")
        print(markdown(tables[s["scene"]]))
    if len(scenes) > 1:
        tables["all scenes"] = table_rows([r for s in scenes for r in s["records"]])
        print(f"\nall scenes ({len(scenes)}; every query weighs the same)\n")
        print(markdown(tables["all scenes"]))
    if a.json:
        from realm._runs import finite
        from realm._util import write_json_atomic

        meta = {k: v for k, v in vars(a).items() if k != "sets"}
        meta["set_config"] = dataclasses.asdict(a.sets)
        write_json_atomic(
            Path(a.json),
            finite({"args": meta, "where": where, "wall_s": wall, "tables": tables, "scenes": scenes}),
        )
        print(f"\nwrote {a.json}")


if __name__ == "__main__":
    main()
