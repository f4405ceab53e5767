"""Identity-field build benchmark: simulated masks -> lifting -> held-out quality.

The scene is realm.sim's procedural room (``generate_scene``) resampled to ``--gaussians`` Gaussians
(benchmarks/_bigscene.py) with ``--views`` training and ``--test-views`` held-out cameras; ground-truth
id maps are rendered in memory with ``realm.agent.GroundTruthOracle`` (setup, not timed as build).
Stages timed (CUDA synchronised before every clock read), as ``realm field build --masks sim`` runs them:

* masks: ``realm.sim.simulate_instance_masks`` on every training view's GT map (an EVALUATION TOOL:
  SAM-like errors drawn from ground truth), resized to the training resolution;
* lifting: ``realm.field.lift_masks`` (one render and backward pass per view for the blend weight of
  every Gaussian in every mask, masks matched across views, a label per Gaussian) and
  ``realm.field.labels_field``; ``--max-side`` overrides ``LiftConfig.max_side``;
* quality: rendered id maps on the held-out views vs ground truth (``realm.field.best_match_iou``, mean
  over GT instances, and over queryable objects only) and per-Gaussian ``label_purity``.

Diagnostics (untimed): the associated training masks against GT (best-match IoU on the training views),
and with ``--reference`` (default on, off with --quick) the GT ids themselves lifted as associated
masks: the gap between the two held-out IoUs is what the masks and their matching cost. ``--masks perfect`` feeds the association the GT ids renumbered at random per view
instead of simulated masks, which isolates the association's own errors.

GPU (goal: build under 5 minutes on an H100 for >= 500k Gaussians and 150 views):
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_field.py
CPU smoke (tiny scene): python benchmarks/bench_field.py --quick
"""

from __future__ import annotations

import argparse
import dataclasses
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
    Clock,
    build_big_scene,
    device_name,
    finish_report,
    print_table,
    render_backend,
    render_gt_maps,
    resolve,
)

QUICK = dict(gaussians=5000, views=12, test_views=3, preset="small", width=64, height=48, device="cpu")
"""``--quick``: a tiny CPU scene (values for options left at their defaults)."""
DEFAULTS = dict(
    gaussians=500_000,
    views=150,
    test_views=12,
    preset="default",
    width=320,
    height=240,
    device="auto",
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=None, help="Gaussians in the scene (default 500000)")
    ap.add_argument("--views", type=int, default=None, help="training views (default 150)")
    ap.add_argument("--test-views", type=int, default=None, help="held-out views (default 12)")
    ap.add_argument("--max-side", type=int, default=None, help="lifting resolution (default: LiftConfig)")
    ap.add_argument("--width", type=int, default=None, help="native image width (default 320)")
    ap.add_argument("--height", type=int, default=None, help="native image height (default 240)")
    ap.add_argument("--preset", default=None, help="realm.sim preset (default 'default')")
    ap.add_argument("--device", default=None, help="'auto' (default), 'cuda', 'cpu'")
    ap.add_argument("--backend", default="auto", help="render backend: auto, gsplat, torch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gt-batch", type=int, default=16, help="cameras per ground-truth render call")
    ap.add_argument(
        "--masks",
        choices=["sim", "perfect"],
        default="sim",
        help="'sim': simulated SAM-like masks; 'perfect': GT ids renumbered at random per view (isolates "
        "the association's own errors)",
    )
    ap.add_argument(
        "--reference",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also train a field on the GT ids (perfect masks + association), untimed (default: on, off with --quick)",
    )
    ap.add_argument("--quick", action="store_true", help="tiny CPU scene (5k Gaussians, 12 views)")
    ap.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's; 1 with --quick)"
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    if args.quick and args.threads is None:
        args.threads = 1  # many small ops: extra threads only slow a busy small machine down
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.reference is None:
        args.reference = not args.quick
    base = {**DEFAULTS, **(QUICK if args.quick else {})}
    for k, v in base.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.max_side is None:
        from realm.field import LiftConfig

        args.max_side = 64 if args.quick else LiftConfig().max_side
    return args


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark; returns the report (also printed by :func:`main`)."""
    from realm._io import resize_nearest
    from realm.field import LiftConfig, best_match_iou, labels_field, lift_masks
    from realm.field._build import peak_rss_mb

    dev = resolve(args.device)
    backend = render_backend(args.backend, dev)
    clock = Clock(dev)
    setup = Clock(dev)
    with setup("scene (generate + resample)"):
        big = build_big_scene(
            args.gaussians,
            num_train=args.views,
            num_test=args.test_views,
            width=args.width,
            height=args.height,
            preset=args.preset,
            seed=args.seed,
            device=dev,
        )
    scene = big.scene
    with setup("ground-truth id maps (train + test)"):
        gt_train = render_gt_maps(scene, big.train, batch=args.gt_batch, backend=args.backend)
        gt_test = render_gt_maps(scene, big.test, batch=args.gt_batch, backend=args.backend)

    cfg = LiftConfig(max_side=args.max_side)
    small = big.train.fit_max_side(cfg.max_side)

    with clock("masks (simulated)"):
        masks = [
            resize_nearest(
                _masks(g, args, big.train.names[i]), height=int(small.height[i]), width=int(small.width[i])
            )
            for i, g in enumerate(gt_train)
        ]
    with clock("lifting (blend weights per mask, matching, labels)"):
        assoc = lift_masks(scene, small, masks, cfg=cfg, backend=args.backend)
        field = labels_field(assoc, sharpness=cfg.sharpness)
    with clock("quality (held-out renders + IoU + purity)"):
        quality = _quality(field, big, gt_test, batch=args.gt_batch, backend=args.backend)
    # diagnostics, not timed: the associated training masks against GT, and (--reference) the lifting
    # of the GT ids themselves (perfect masks, already associated: what the geometry allows)
    gt_small = [
        resize_nearest(g, height=int(small.height[i]), width=int(small.width[i]))
        for i, g in enumerate(gt_train)
    ]
    assoc_iou = best_match_iou(assoc.id_maps, gt_small)
    quality["association_iou_mean_train_views"] = (
        float(np.mean(list(assoc_iou.values()))) if assoc_iou else 0.0
    )
    reference = None
    if args.reference:
        t0 = time.perf_counter()
        ref = labels_field(
            lift_masks(scene, small, gt_small, cfg=cfg, backend=args.backend, associated=True),
            sharpness=cfg.sharpness,
        )
        reference = _quality(ref, big, gt_test, batch=args.gt_batch, backend=args.backend)
        reference["seconds"] = time.perf_counter() - t0

    st = clock.seconds
    build = sum(v for k, v in st.items() if not k.startswith("quality"))
    report: dict[str, Any] = {
        "benchmark": "identity-field build",
        "device": device_name(dev),
        "render_backend": backend,
        "masks": args.masks,
        "scene": big.source,
        "gaussians": scene.num_gaussians,
        "train_views": len(big.train),
        "test_views": len(big.test),
        "native_resolution": [int(big.train.width[0]), int(big.train.height[0])],
        "train_resolution": [int(small.width[0]), int(small.height[0])],
        "lift_config": dataclasses.asdict(cfg),
        "setup_s": dict(setup.seconds),
        "stages_s": dict(st),
        "build_total_s": build,
        "build_plus_quality_s": build + st["quality (held-out renders + IoU + purity)"],
        "peak_rss_mb": peak_rss_mb(),
        "gt_instances_in_scene": int(len(big.instances)),
        "associated_ids": int(assoc.num_objects),
        "quality": quality,
        "reference_gt_ids": reference,
    }
    return report


def _masks(gt: np.ndarray, args: argparse.Namespace, view: str) -> np.ndarray:
    """One view's masks: simulated SAM-like masks, or ('perfect') the GT ids renumbered at random."""
    from realm.sim import simulate_instance_masks
    from realm.sim._masks import seeded_rng

    if args.masks == "sim":
        return simulate_instance_masks(gt, seed=args.seed, view_key=view)
    perm = np.concatenate([[0], seeded_rng(args.seed, "perfect-masks", view).permutation(int(gt.max())) + 1])
    return perm[gt].astype(np.int32)


def _quality(field: Any, big: Any, gt_test: list[np.ndarray], *, batch: int, backend: str) -> dict[str, Any]:
    """Held-out best-match IoU (all GT instances, queryable objects) and per-Gaussian label purity."""
    from realm.field import best_match_iou, label_purity

    preds = []
    for s in range(0, len(big.test), batch):
        preds.extend(field.render_ids(big.scene, big.test[s : s + batch], backend=backend).cpu().numpy())
    per = best_match_iou(preds, gt_test)
    purity = label_purity(field.gaussian_labels().cpu().numpy(), big.gt_ids.cpu().numpy())
    objs = [k for k in big.object_ids if k in per]
    return {
        "held_out_views": len(gt_test),
        "best_match_iou_mean_all": float(np.mean(list(per.values()))) if per else 0.0,
        "best_match_iou_mean_objects": float(np.mean([per[k] for k in objs])) if objs else float("nan"),
        "objects_seen": len(objs),
        "label_purity": float(purity),
        "best_match_iou_per_instance": {
            big.instances[k - 1].name: round(v, 4) for k, v in sorted(per.items())
        },
    }


def print_report(r: dict[str, Any]) -> None:
    print(f"\nidentity-field build benchmark on {r['device']}, render backend {r['render_backend']!r}")
    print(f"scene: {r['scene']}; {r['train_views']} train + {r['test_views']} held-out views")
    print(
        f"native {r['native_resolution'][0]}x{r['native_resolution'][1]}, lifted at "
        f"{r['train_resolution'][0]}x{r['train_resolution'][1]} (LiftConfig defaults otherwise)"
    )
    if r["masks"] == "sim":
        print("masks are SIMULATED from ground truth (realm.sim, an evaluation tool), not SAM")
    else:
        print("masks are PERFECT: ground-truth ids renumbered at random per view (association diagnostic)")
    print_table("setup (not part of the build)", [(k, f"{v:.3f}") for k, v in r["setup_s"].items()])
    rows = [(k, f"{v:.3f}") for k, v in r["stages_s"].items()]
    rows += [
        ("**build total (all stages above but quality)**", f"**{r['build_total_s']:.3f}**"),
        ("build + quality", f"{r['build_plus_quality_s']:.3f}"),
    ]
    print_table("identity-field build", rows)
    q = r["quality"]
    print(
        f"\nassociated ids: {r['associated_ids']} (GT instances in the scene: {r['gt_instances_in_scene']}); "
        f"peak resident memory {r['peak_rss_mb']:.0f} MB"
    )
    print(
        f"held-out best-match IoU (mean over GT instances, {q['held_out_views']} views): {q['best_match_iou_mean_all']:.4f}"
    )
    print(
        f"held-out best-match IoU (mean over {q['objects_seen']} queryable objects): {q['best_match_iou_mean_objects']:.4f}"
    )
    print(f"per-Gaussian label purity: {q['label_purity']:.4f}")
    print(
        f"associated training masks vs GT (best-match IoU, training views): "
        f"{q['association_iou_mean_train_views']:.4f}"
    )
    ref = r.get("reference_gt_ids")
    if ref is not None:
        print(
            f"reference, the GT ids lifted (perfect masks, already associated; untimed, "
            f"{ref['seconds']:.1f} s): held-out best-match IoU {ref['best_match_iou_mean_all']:.4f} "
            f"(objects {ref['best_match_iou_mean_objects']:.4f}), label purity {ref['label_purity']:.4f}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    report = run(args)
    return finish_report(report, t0=t0, print_report=print_report, json_path=args.json)


if __name__ == "__main__":
    raise SystemExit(main())
