"""Query benchmark: realm's own time per query (everything but the 2D models), per stage.

``realm.agent.QueryEngine.run`` returns per-stage seconds: ``ours_*`` (realm's work), ``mllm_*``
(grounder), ``sam_*`` (segmenter), ``total``, ``ours_total = total - mllm - sam``. The grounder and
segmenter here are realm.sim's SIMULATED models (EVALUATION TOOLS that read the ground truth of the
exact view); their time is not realm's and is only listed for completeness. They need ground-truth id
maps of every view shown to them, which QueryEngine asks a ``GroundTruthOracle`` for inside the
``ours_global_views`` / ``ours_local_views`` timers; this benchmark times those oracle renders itself
(CUDA-synchronised) and also reports ``ours_total`` without them (what a real session costs).

Scene: realm.sim's procedural room resampled to ``--gaussians`` (benchmarks/_bigscene.py), ``--views``
training cameras (the K-means pool). Identity field (``--field``):

* ``gt`` (default): built directly from ground truth, no training: Gaussian i's feature is
  ``E[id_i - 1] + noise`` with E (K, 16) seeded random unit vectors (16 channels), noise N(0, ``--gt-noise``^2) per channel, classifier weight
  ``--gt-scale * E``, bias 0;
* ``train``: ``realm.field.lift_masks`` of the ground-truth id maps of the
  training views (already associated, so no mask simulation / association).

Per device: the first query of the process ('first': imports, kernel loads), then on a FRESH engine the
'cold' query (cache miss: K-means over the poses, candidate-view renders and id maps, per-Gaussian
labels) and ``--queries`` 'warm' queries (cached candidates; median per stage over the warm queries
that reached refinement, i.e. ran the whole pipeline, or over all when none did). CUDA is synchronised
before and after every query; 'wall' is that synchronised time.

GPU (goal: warm ours_total under 0.5 s on an H100, >= 1M Gaussians), then the CPU on a small scene:
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_query.py
CPU smoke (tiny scene): python benchmarks/bench_query.py --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE))
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _bigscene import (  # noqa: E402
    BigScene,
    _sync,
    build_big_scene,
    device_name,
    print_table,
    render_backend,
    render_gt_maps,
    resolve,
    write_json,
)

SIZES = {
    "cuda": dict(gaussians=1_000_000, views=150, width=640, height=480, queries=8, preset="default"),
    "cpu": dict(gaussians=10_000, views=48, width=160, height=120, queries=3, preset="small"),
    "quick": dict(gaussians=5000, views=12, width=64, height=48, queries=2, preset="small"),
}
"""Scene sizes per run kind (options left unset take these)."""

STAGES = [
    "ours_global_views",
    "ours_vote",
    "ours_coarse",
    "ours_local_views",
    "ours_local_filter",
    "ours_refine",
    "mllm_global",
    "mllm_local",
    "sam_global",
    "sam_local",
    "total",
    "ours_total",
]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto", help="'auto' (default: cuda if available), 'cuda', 'cpu'")
    ap.add_argument("--gaussians", type=int, default=None, help="Gaussians (default: 1M on cuda, 10k on cpu)")
    ap.add_argument("--views", type=int, default=None, help="training cameras (default: 150 cuda, 48 cpu)")
    ap.add_argument("--width", type=int, default=None, help="image width (default: 640 cuda, 160 cpu)")
    ap.add_argument("--height", type=int, default=None, help="image height (default: 480 cuda, 120 cpu)")
    ap.add_argument("--queries", type=int, default=None, help="warm queries (default: 8 cuda, 3 cpu)")
    ap.add_argument("--preset", default=None, help="realm.sim preset (default: 'default' cuda, 'small' cpu)")
    ap.add_argument("--field", choices=["gt", "train"], default="gt", help="how the identity field is made")
    ap.add_argument("--gt-noise", type=float, default=0.05, help="feature noise std for --field gt")
    ap.add_argument("--gt-scale", type=float, default=10.0, help="classifier scale for --field gt")
    ap.add_argument("--grounder", default="sim", help="simulated grounder spec (realm.sim), e.g. 'sim:p=0.3'")
    ap.add_argument("--segmenter", default="sim", help="simulated segmenter spec (realm.sim)")
    ap.add_argument("--backend", default="auto", help="render backend: auto, gsplat, torch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--refine-steps",
        type=int,
        default=None,
        help="QueryConfig.steps (default: QueryConfig's; --quick: 5)",
    )
    ap.add_argument(
        "--no-first", action="store_true", help="skip the separate first-query-of-the-process run"
    )
    ap.add_argument("--no-cpu", action="store_true", help="after a CUDA run, skip the small CPU run")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="tiny CPU scene only (5k Gaussians, 12 views, 5 refinement steps)",
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's; 1 with --quick)"
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    if args.quick and args.threads is None:
        args.threads = 1  # many small ops: extra threads only slow a busy small machine down
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.device = "cpu"
        args.no_cpu = True
        args.no_first = True
        if args.refine_steps is None:
            args.refine_steps = 5
    return args


def _sizes(args: argparse.Namespace, kind: str, *, explicit: bool) -> dict[str, Any]:
    """The run's sizes: the kind's defaults, overridden by options given (only for the primary run)."""
    out = dict(SIZES[kind])
    if explicit:
        for k in out:
            v = getattr(args, k)
            if v is not None:
                out[k] = v
    return out


class TimedOracle:
    """A GroundTruthOracle that records the (CUDA-synchronised) seconds of each of its renders.

    QueryEngine asks it once for the global views and once for the local views of a query."""

    def __init__(self, oracle: Any):
        self.oracle = oracle
        self.calls: list[float] = []

    def id_maps(self, cameras: Any) -> np.ndarray:
        _sync(self.oracle.scene.device)
        t0 = time.perf_counter()
        out = self.oracle.id_maps(cameras)
        _sync(self.oracle.scene.device)
        self.calls.append(time.perf_counter() - t0)
        return out


def gt_field(big: BigScene, *, noise: float, scale: float, seed: int) -> Any:
    """An IdentityField made from ground truth (see the module docstring), no training."""
    from realm.field import IdentityField

    k = len(big.instances)
    d = 16  # a learned field's feature size
    gen = torch.Generator(device="cpu").manual_seed(seed)
    emb = torch.randn(k, d, generator=gen)
    emb = emb / emb.norm(dim=1, keepdim=True)
    ids = big.gt_ids.cpu()
    feats = emb[(ids - 1).clamp_min(0)] + noise * torch.randn(len(ids), d, generator=gen)
    dev = big.scene.device
    return IdentityField(
        features=feats.to(dev),
        weight=(scale * emb).to(dev),
        bias=torch.zeros(k, device=dev),
        provenance={"built_from": "ground truth (benchmark)", "noise": noise, "scale": scale},
    )


def lifted_field(big: BigScene, *, backend: str) -> Any:
    """The lifting of the training views' ground-truth id maps (already associated), as the field."""
    from realm.field import LiftConfig, labels_field, lift_masks

    cfg = LiftConfig()
    small = big.train.fit_max_side(cfg.max_side)
    maps = render_gt_maps(big.scene, small, backend=backend)
    top = len(big.instances)
    lifting = lift_masks(big.scene, small, maps, cfg=cfg, backend=backend, associated=True)
    f = labels_field(lifting, sharpness=10)
    # class k - 1 predicts lifted object k; map it to the ground-truth id its masks carry
    gt_of = {k: gt for a in lifting.mask_assignment for gt, k in a.items() if k > 0}
    w = torch.zeros(top, f.feature_dim, device=f.weight.device)
    b = torch.full((top,), -1e4, device=f.bias.device)
    for k, gt in gt_of.items():
        w[gt - 1], b[gt - 1] = f.weight[k - 1], f.bias[k - 1]
    return dataclasses.replace(f, weight=w, bias=b)


def _queries(big: BigScene) -> list[tuple[str, int]]:
    """(explicit prompt, GT id) of every queryable object with a prompt."""
    out = []
    for inst in big.instances:
        p = big.prompts.get(inst.name)
        if inst.kind == "object" and p and p.get("explicit"):
            out.append((p["explicit"][0], int(inst.id)))
    return out


def run_device(args: argparse.Namespace, dev: torch.device, sizes: dict[str, Any]) -> dict[str, Any]:
    """One device's measurements."""
    from realm.agent import GroundTruthOracle, QueryConfig, QueryEngine
    from realm.sim import make_simulated_grounder, make_simulated_segmenter

    backend = render_backend(args.backend, dev)
    setup: dict[str, float] = {}
    t0 = time.perf_counter()
    big = build_big_scene(
        sizes["gaussians"],
        num_train=sizes["views"],
        num_test=1,
        width=sizes["width"],
        height=sizes["height"],
        preset=sizes["preset"],
        seed=args.seed,
        device=dev,
    )
    setup["scene (generate + resample)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.field == "gt":
        field = gt_field(big, noise=args.gt_noise, scale=args.gt_scale, seed=args.seed)
        field_how = (
            f"from ground truth (E[id] + N(0, {args.gt_noise}^2), classifier {args.gt_scale} E; no training)"
        )
    else:
        field = lifted_field(big, backend=args.backend)
        field_how = "lift_masks of the ground-truth id maps (already associated)"
    _sync(dev)
    setup["identity field"] = time.perf_counter() - t0
    purity = float((field.gaussian_labels().cpu() == big.gt_ids.cpu()).float().mean())

    instances = [i.to_json() for i in big.instances]
    grounder = make_simulated_grounder(args.grounder, instances=instances, prompts=big.prompts)
    segmenter = make_simulated_segmenter(args.segmenter)
    queries = _queries(big)
    assert queries, "the scene has no queryable object with a prompt"
    cfg = QueryConfig(seed=args.seed)
    if args.refine_steps is not None:
        cfg = dataclasses.replace(cfg, steps=args.refine_steps)

    def engine() -> tuple[Any, TimedOracle]:
        oracle = TimedOracle(GroundTruthOracle(big.scene, big.gt_ids, backend=args.backend))
        return QueryEngine(
            big.scene, field, big.train, cfg=cfg, backend=args.backend, ground_truth=oracle
        ), oracle

    def one(eng: Any, oracle: TimedOracle, q: tuple[str, int]) -> dict[str, Any]:
        oracle.calls = []
        _sync(dev)
        t = time.perf_counter()
        res = eng.run(q[0], grounder, segmenter)
        _sync(dev)
        wall = time.perf_counter() - t
        tm = dict(res.timings)
        # one oracle call per LMSeg stage: global first, local last (when the query got there), and
        # in between fallback views (nothing grounded) and verification close-ups (a close vote)
        calls = list(oracle.calls)
        assert len(calls) <= 4, calls
        tm["sim_oracle_global"] = calls.pop(0) if calls else 0.0
        if "ours_local_views" in tm and calls:
            tm["sim_oracle_local"] = calls.pop()
        if calls:
            tm["sim_oracle_other"] = sum(calls)
        tm["sim_oracle"] = sum(oracle.calls)
        # QueryEngine already keeps its oracle time ('oracle_gt') out of ours_total; this check is kept
        tm["ours_total_excl_oracle"] = tm["total"] - tm["mllm_total"] - tm["sam_total"] - tm["sim_oracle"]
        tm["wall"] = wall
        return {
            "query": q[0],
            "found": bool(res.found),
            "correct": res.target_id == q[1],
            "local_views": len(res.local_views),
            "refined_gaussians": int(res.mask3d.sum()),
            "timings": tm,
        }

    first = None
    if not args.no_first:
        t0 = time.perf_counter()
        e0, o0 = engine()
        first = one(e0, o0, queries[0])
        setup["first query of the process"] = time.perf_counter() - t0
        del e0
    eng, orc = engine()
    cold = one(eng, orc, queries[0])
    warm = [one(eng, orc, queries[(i + 1) % len(queries)]) for i in range(sizes["queries"])]
    return {
        "device": device_name(dev),
        "render_backend": backend,
        "scene": big.source,
        "gaussians": big.scene.num_gaussians,
        "train_views": len(big.train),
        "resolution": [int(big.train.width[0]), int(big.train.height[0])],
        "field": field_how,
        "field_label_accuracy": purity,
        "grounder": getattr(grounder, "name", args.grounder),
        "segmenter": getattr(segmenter, "name", repr(segmenter)),
        "query_config": dataclasses.asdict(cfg),
        "setup_s": setup,
        "first": first,
        "cold": cold,
        "warm": warm,
        "warm_median_s": _medians(warm),
        "max_abs_wall_minus_total_s": max(
            abs(r["timings"]["wall"] - r["timings"]["total"]) for r in [first, cold, *warm] if r is not None
        ),
    }


def _medians(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Median per stage over the runs that reached refinement (the full pipeline; early exits skip the
    local stage and are cheaper), or over all runs when none did."""
    full = [r for r in runs if "ours_refine" in r["timings"]]
    runs = full or runs
    keys = {k for r in runs for k in r["timings"]}
    out = {}
    for k in keys:
        vals = [r["timings"][k] for r in runs if k in r["timings"]]
        out[k] = {"median": statistics.median(vals), "n": len(vals)}
    return out


def _row_keys(r: dict[str, Any]) -> list[str]:
    have = set(r["cold"]["timings"]) | set(r["warm_median_s"])
    if r["first"] is not None:
        have |= set(r["first"]["timings"])
    order = [
        "ours_global_views",
        "sim_oracle_global",
        *STAGES[1:4],
        "sim_oracle_local",
        *STAGES[4:6],
        "refine_steps_only",
        *STAGES[6:],
        "sim_oracle",
        "ours_total_excl_oracle",
        "wall",
    ]
    return [k for k in order if k in have]


LABELS = {
    "refine_steps_only": "  of ours_refine: the optimisation steps alone (rest = set-up)",
    "mllm_global": "mllm_global (SIMULATED grounder, not ours)",
    "mllm_local": "mllm_local (SIMULATED grounder, not ours)",
    "sam_global": "sam_global (SIMULATED segmenter, not ours)",
    "sam_local": "sam_local (SIMULATED segmenter, not ours)",
    "sim_oracle_global": "  GT-oracle renders for the simulated models (global; not in ours_*)",
    "sim_oracle_local": "  GT-oracle renders for the simulated models (local; not in ours_*)",
    "sim_oracle": "GT-oracle renders, both (evaluation only, excluded from ours_total)",
    "ours_total": "**ours_total** (as QueryEngine reports it)",
    "ours_total_excl_oracle": "total - MLLM - SAM - oracle (cross-check of ours_total)",
    "wall": "wall (CUDA-synchronised around run)",
}


def print_report(r: dict[str, Any]) -> None:
    print(f"\nquery benchmark on {r['device']}, render backend {r['render_backend']!r}")
    print(
        f"scene: {r['scene']}; {r['train_views']} training cameras at {r['resolution'][0]}x{r['resolution'][1]}"
    )
    print(f"identity field: {r['field']}; per-Gaussian label accuracy vs GT {r['field_label_accuracy']:.4f}")
    print(
        f"2D models: {r['grounder']} and {r['segmenter']} -- SIMULATED evaluation tools reading ground "
        "truth; their time is not realm's"
    )
    print_table("setup (not per query)", [(k, f"{v:.3f}") for k, v in r["setup_s"].items()])
    rows = []
    for k in _row_keys(r):
        f = r["first"]["timings"].get(k) if r["first"] is not None else None
        c = r["cold"]["timings"].get(k)
        w = r["warm_median_s"].get(k)
        rows.append(
            (
                LABELS.get(k, k),
                "-" if f is None else f"{f:.4f}",
                "-" if c is None else f"{c:.4f}",
                "-" if w is None else f"{w['median']:.4f} (n={w['n']})",
            )
        )
    print_table(
        "seconds per query",
        rows,
        header=(
            "stage",
            "first in process",
            "cold (fresh engine)",
            f"warm median ({len(r['warm'])} queries)",
        ),
    )
    runs = [x for x in [r["first"], r["cold"], *r["warm"]] if x is not None]
    print(
        f"\nqueries found {sum(x['found'] for x in runs)}/{len(runs)}, correct target "
        f"{sum(x['correct'] for x in runs)}/{len(runs)}, reached refinement "
        f"{sum('ours_refine' in x['timings'] for x in runs)}/{len(runs)}; "
        f"max |wall - timings['total']| = {r['max_abs_wall_minus_total_s'] * 1000:.2f} ms"
    )


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The primary device's report, then (after a CUDA run, unless --no-cpu) the small CPU run's."""
    dev = resolve(args.device)
    kind = "quick" if args.quick else dev.type
    reports = [run_device(args, dev, _sizes(args, kind, explicit=True))]
    if dev.type == "cuda" and not args.no_cpu:
        cpu_args = argparse.Namespace(**{**vars(args), "backend": "torch", "no_first": True})
        reports.append(run_device(cpu_args, torch.device("cpu"), _sizes(args, "cpu", explicit=False)))
    return reports


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    reports = run(args)
    for r in reports:
        print_report(r)
    print(f"\nwall clock, everything: {time.perf_counter() - t0:.1f} s")
    if args.json is not None:
        write_json(args.json, reports)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
