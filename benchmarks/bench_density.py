"""Density sweep of the identity field: the same scene resampled to 1x, 3x, 10x ... Gaussians.

The scene is realm.sim's procedural room (``generate_scene``, ``--preset``), optionally given trained-3DGS
statistics first (``--trainlike``: ``realm.sim.trainlike_scene``), then resampled to each multiple of
its Gaussian count with ``benchmarks/_bigscene.resample_gaussians`` (copies that keep each surfel's
covariance: the same surfaces, denser). Every density sees the same cameras and SIMULATED masks
(``realm.sim.simulate_instance_masks``, an EVALUATION TOOL drawing SAM-like errors from ground truth)
with the same seed. ``--reference own`` (default): each density's ground-truth id maps, train and held-out,
are rendered from its own resampled scene (its exact per-Gaussian ids) and its masks drawn from those, so
the masks and the held-out truth fit the geometry that is segmented; the resampling moves the rendered
boundaries (the 10x room's own held-out id maps match the 1x room's at best-match IoU 0.88 only: small
objects and the painting's edges), which ``--reference base`` (one set of maps and masks, rendered from the
1x scene, as the earlier sweeps) counts as a loss of the field. The held-out IoU against the 1x maps is
reported in both cases ("IoU vs 1x GT"). Per density:
the lifting with its default settings (``realm.field.lift_masks``, blend weights per mask), the held-out
best-match IoU per GT instance of the field (the labels rendered), and the number of ids against the
number of GT instances the training views show.

Target (issue: real-scene statistics): IoU at 10x within 0.03 of 1x, ids within 10 % of the instances.

CPU (small preset, 1x/3x/10x, one thread):
    PYTHONPATH=src python benchmarks/bench_density.py --threads 1
GPU (the default room, 1x/3x/10x = 52k/157k/525k Gaussians):
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_density.py --device cuda \
        --preset default --json density.json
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
    BigScene,
    device_name,
    finish_report,
    print_table,
    render_backend,
    render_gt_maps,
    resample_gaussians,
    resolve,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small", help="realm.sim preset (default 'small')")
    ap.add_argument("--factors", type=float, nargs="+", default=[1, 3, 10], help="density multiples")
    ap.add_argument("--views", type=int, default=0, help="training views (0: the preset's)")
    ap.add_argument("--test-views", type=int, default=0, help="held-out views (0: the preset's)")
    ap.add_argument(
        "--reference",
        default="own",
        choices=["own", "base"],
        help="ground truth and masks per density from its own scene (default) or all from the 1x scene",
    )
    ap.add_argument("--trainlike", action="store_true", help="give the scene trained-3DGS statistics first")
    ap.add_argument("--device", default="cpu", help="'cpu' (default), 'cuda' or 'auto'")
    ap.add_argument("--backend", default="auto", help="render backend: auto, gsplat, torch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gt-batch", type=int, default=8, help="cameras per ground-truth render call")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    return args


def base_scene(args: argparse.Namespace, dev: torch.device) -> BigScene:
    """The preset's room (trained-like with ``--trainlike``) on ``dev``, ground truth attached."""
    from realm.sim import SynthConfig, TrainLikeConfig, generate_scene, trainlike_scene

    t0 = time.perf_counter()
    views = {"num_train_views": args.views, "num_test_views": args.test_views}
    cfg = SynthConfig.preset(args.preset, seed=args.seed, **{k: v for k, v in views.items() if v > 0})
    synth = generate_scene(cfg)
    g = synth.gaussians
    g = g.replace(attributes={"instance_id": g.attributes["instance_id"].to(torch.int64)})
    source = (
        f"realm.sim.generate_scene(preset={args.preset!r}, seed={args.seed}): {g.num_gaussians} Gaussians"
    )
    if args.trainlike:
        g = trainlike_scene(g, TrainLikeConfig(seed=args.seed))
        source += f", trained-like ({g.num_gaussians})"
    return BigScene(
        scene=g.to(dev),
        train=synth.train_cameras,
        test=synth.test_cameras,
        instances=list(synth.instances),
        prompts=synth.prompts,
        source=source,
        seconds=time.perf_counter() - t0,
    )


def simulated_masks(big: BigScene, gt_train: list[np.ndarray], small: Any, seed: int) -> list[np.ndarray]:
    """SIMULATED masks (an evaluation tool) of the training views from their ground-truth id maps,
    at the training resolution of ``small``."""
    from realm._io import resize_nearest
    from realm.sim import simulate_instance_masks

    return [
        resize_nearest(
            simulate_instance_masks(g, seed=seed, view_key=big.train.names[i]),
            width=int(small.width[i]),
            height=int(small.height[i]),
        )
        for i, g in enumerate(gt_train)
    ]


def reference_maps(
    big: BigScene,
    scene: Any,
    base_gt: tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]],
    small: Any,
    args: argparse.Namespace,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """(train id maps, held-out id maps, masks) of the resampled ``scene``: with ``--reference own``
    rendered from its own per-Gaussian ids (masks drawn from them, same seed); else the 1x ``base_gt``."""
    if args.reference != "own" or scene.num_gaussians == big.scene.num_gaussians:
        return base_gt
    gt_train = render_gt_maps(scene, big.train, batch=args.gt_batch, backend=args.backend)
    gt_test = render_gt_maps(scene, big.test, batch=args.gt_batch, backend=args.backend)
    return gt_train, gt_test, simulated_masks(big, gt_train, small, args.seed)


def run_density(
    big: BigScene,
    factor: float,
    base_gt: tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]],
    args: argparse.Namespace,
) -> dict[str, Any]:
    """Lifting (default settings) + held-out quality of ``big`` resampled to ``factor`` x its Gaussians;
    ``base_gt``: the 1x scene's (train id maps, held-out id maps, masks), used as they are with
    ``--reference base``."""
    from bench_field import _quality
    from realm.field import LiftConfig, best_match_iou, labels_field, lift_masks

    n = max(1, round(big.scene.num_gaussians * factor))
    scene = resample_gaussians(big.scene, n, seed=args.seed)
    dense = dataclasses.replace(big, scene=scene)
    cfg = LiftConfig()
    small = big.train.fit_max_side(cfg.max_side)
    gt_train, gt_test, masks = reference_maps(big, scene, base_gt, small, args)
    t0 = time.perf_counter()
    lifting = lift_masks(scene, small, masks, cfg=cfg, backend=args.backend)
    t1 = time.perf_counter()
    field = labels_field(lifting, sharpness=cfg.sharpness)
    q = _quality(field, dense, gt_test, batch=args.gt_batch, backend=args.backend)
    preds = [
        field.render_ids(scene, big.test[s : s + 1], backend=args.backend)[0].cpu().numpy()
        for s in range(len(big.test))
    ]
    vs_base = best_match_iou(preds, base_gt[1])
    q["iou_vs_base_gt"] = float(np.mean(list(vs_base.values()))) if vs_base else 0.0
    seen = {int(i) for g in gt_train for i in np.unique(g) if i > 0}
    return {
        "factor": factor,
        "gaussians": n,
        "ids": int(lifting.num_objects),
        "instances_in_train_views": len(seen),
        "seconds": {"lifting": t1 - t0},
        "quality": q,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from realm.field import LiftConfig

    dev = resolve(args.device)
    backend = render_backend(args.backend, dev)
    big = base_scene(args, dev)
    gt_train = render_gt_maps(big.scene, big.train, batch=args.gt_batch, backend=args.backend)
    gt_test = render_gt_maps(big.scene, big.test, batch=args.gt_batch, backend=args.backend)
    small = big.train.fit_max_side(LiftConfig().max_side)
    base_gt = (gt_train, gt_test, simulated_masks(big, gt_train, small, args.seed))
    rows = [run_density(big, f, base_gt, args) for f in args.factors]
    return {
        "benchmark": "identity-field density sweep",
        "device": device_name(dev),
        "render_backend": backend,
        "scene": big.source,
        "train_views": len(big.train),
        "test_views": len(big.test),
        "reference": args.reference,
        "instances": [i.name for i in big.instances],
        "densities": rows,
    }


def print_report(r: dict[str, Any]) -> None:
    print(f"\nidentity-field density sweep on {r['device']}, render backend {r['render_backend']!r}")
    print(
        f"scene: {r['scene']}; {r['train_views']} train + {r['test_views']} held-out views, default lifting"
    )
    print("masks are SIMULATED from ground truth (realm.sim, an evaluation tool), not SAM")
    ref = r.get("reference", "base")
    print(f"ground truth and masks per density: {'its own scene' if ref == 'own' else 'the 1x scene'}")
    rows = []
    base = None
    for d in r["densities"]:
        q = d["quality"]
        base = q["best_match_iou_mean_all"] if base is None else base
        inst = d["instances_in_train_views"]
        rows.append(
            (
                f"{d['factor']:g}x",
                str(d["gaussians"]),
                f"{q['best_match_iou_mean_all']:.4f}",
                f"{q['best_match_iou_mean_all'] - base:+.4f}",
                f"{q.get('iou_vs_base_gt', float('nan')):.4f}",
                f"{q['best_match_iou_mean_objects']:.4f}",
                f"{d['ids']} / {inst}",
                f"{(d['ids'] - inst) / max(inst, 1):+.0%}",
                f"{d['seconds']['lifting']:.1f}",
            )
        )
    header = (
        "density",
        "Gaussians",
        "held-out IoU",
        "vs 1x",
        "IoU vs 1x GT",
        "objects IoU",
        "ids / instances",
        "ids off",
    )
    print_table("held-out best-match IoU and ids per density", rows, header + ("lifting s",))
    names = sorted({k for d in r["densities"] for k in d["quality"]["best_match_iou_per_instance"]})
    per = [
        (
            k,
            *(
                f"{d['quality']['best_match_iou_per_instance'].get(k, float('nan')):.3f}"
                for d in r["densities"]
            ),
        )
        for k in names
    ]
    print_table(
        "held-out best-match IoU per instance",
        per,
        ("instance", *(f"{d['factor']:g}x" for d in r["densities"])),
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    report = run(args)
    return finish_report(report, t0=t0, print_report=print_report, json_path=args.json)


if __name__ == "__main__":
    raise SystemExit(main())
