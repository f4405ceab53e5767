"""Clean surfels against trained-3DGS statistics: the identity field and the full query on one scene.

Writes realm.sim's room (``--preset``, ``--seed``) to OUT/clean and its trained-like copy
(``realm.sim.write_trainlike_scene``: each surfel split, sizes spread, semi-transparent Gaussians,
needles, large faint ones, floaters; ground truth from the clean scene in ``gt_source/``) to OUT/trainlike,
builds an identity field for each from SIMULATED masks (``realm field build --masks sim``), runs every
query (``--queries-per-kind`` per object and kind) with the SIMULATED grounder and segmenter at error
rate ``--p`` (evaluation tools reading ground truth, docs/SIMULATED_MODELS.md) and prints the field's
held-out best-match IoU, the query mIoU (refined and coarse), mIoU per object, and how many Gaussians of
each refined 3D mask lie far (> ``--far`` m) outside its object's ground-truth Gaussians.

CPU:  PYTHONPATH=src python benchmarks/bench_trainlike.py --threads 2
GPU:  source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_trainlike.py --device cuda
"""

from __future__ import annotations

import argparse
import json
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


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench_trainlike_out"), help="output folder")
    ap.add_argument("--preset", default="default", help="realm.sim preset (default 'default')")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--p", type=float, default=0.3, help="simulated-MLLM error rate")
    ap.add_argument("--queries-per-kind", type=int, default=1, help="queries per object and kind (0: all)")
    ap.add_argument("--tracks", nargs="+", default=["clean", "trainlike"], choices=["clean", "trainlike"])
    ap.add_argument("--far", type=float, default=0.1, help="distance (m) beyond which a mask splat is 'far'")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--rebuild", action="store_true", help="rebuild fields even when present")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    return args


def prepare(args: argparse.Namespace) -> dict[str, Path]:
    """Scene folders of the tracks (written when absent)."""
    from realm.sim import SynthConfig, generate_scene, write_scene, write_trainlike_scene

    clean = args.out / "clean"
    if not (clean / "test_mask").is_dir():
        cfg = SynthConfig.preset(args.preset, seed=args.seed)
        write_scene(
            generate_scene(cfg), clean, device=args.device, render_backend=args.backend, overwrite=True
        )
    dirs = {"clean": clean}
    if "trainlike" in args.tracks:
        tl = args.out / "trainlike"
        if not (tl / "gt_source").is_dir():
            write_trainlike_scene(clean, tl, overwrite=True)
        dirs["trainlike"] = tl
    return dirs


def far_splats(mask3d: np.ndarray, means: np.ndarray, gt: np.ndarray, obj_id: int, far: float) -> int:
    """Gaussians of ``mask3d`` farther than ``far`` from every ground-truth Gaussian of ``obj_id``."""
    from scipy.spatial import cKDTree

    sel = np.nonzero(mask3d)[0]
    own = means[gt == obj_id]
    if not len(sel) or not len(own):
        return int(len(sel))
    d, _ = cKDTree(own).query(means[sel])
    return int((d > far).sum())


def ceilings(engine, ds, root: Path, gt: np.ndarray, name_to_id: dict[str, int]) -> dict[str, float]:
    """What the scene's geometry allows: its exact per-Gaussian ids (``gaussian_ids.npy``) rendered as the
    field (held-out best-match IoU against ``gt_ids/``) and, per queried object, its ground-truth
    Gaussians rendered as the 3D mask (query mIoU, scored like the queries)."""
    from realm._io import read_id_map, view_stem
    from realm.eval._metrics import aggregate, score_view
    from realm.eval._runner import _test_truth, render_mask
    from realm.field import best_match_iou
    from realm.render import render_id_map

    test = ds.load_cameras()[ds.view_indices(ds.test_views)]
    ids = torch.as_tensor(gt, device=engine.scene.device)
    preds, gts = [], []
    for i in range(len(test)):
        g = read_id_map(root / "gt_ids" / f"{view_stem(test.names[i])}.png")
        cam = test[i].resized_to(g.shape[1], g.shape[0])
        preds.append(
            render_id_map(engine.scene, cam, ids, background=0, backend=engine.backend)[0].cpu().numpy()
        )
        gts.append(g)
    per = best_match_iou(preds, gts)
    truth, cams = _test_truth(ds)
    records = []
    for obj in {o for o, _ in ds.queries()}:
        views = [v for v in ds.test_views if (v, obj) in truth]
        if not views or cams is None:
            continue
        sub = cams[[ds.test_views.index(v) for v in views]]
        for v, p in zip(views, render_mask(engine, gt == name_to_id[obj], sub), strict=True):
            records.append(score_view(p, truth[(v, obj)], obj=obj, view=v))
    return {
        "field_ceiling": float(np.mean(list(per.values()))) if per else float("nan"),
        "query_ceiling": aggregate(records).miou if records else float("nan"),
    }


def run_track(name: str, root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Field (default settings) and queries on scene ``root``."""
    from realm.agent import Agent
    from realm.eval import read_dataset
    from realm.eval._runner import evaluate
    from realm.field._build import build_field

    field_dir = args.out / f"field_{name}"
    t0 = time.perf_counter()
    if args.rebuild or not (field_dir / "field.json").is_file():
        build_field(
            root,
            f"sim:seed={args.seed}",
            field_dir,
            device=args.device,
            backend=args.backend,
            progress=False,
            log=lambda s: print(f"field {name}: {s}", flush=True),
        )
    t_field = time.perf_counter() - t0
    meta = json.loads((field_dir / "field.json").read_text())
    quality = meta.get("provenance", {}).get("quality") or {}
    session = Agent(
        root,
        field_dir,
        grounder=f"sim:p={args.p},seed={args.seed}",
        segmenter=f"sim:seed={args.seed}",
        device=args.device,
        backend=args.backend,
    )
    ds = read_dataset(root)
    if args.queries_per_kind > 0:
        import dataclasses

        n = args.queries_per_kind
        ds = dataclasses.replace(
            ds,
            prompts={
                o: [q for kind in ("explicit", "implicit") for q in [q for q in qs if q.kind == kind][:n]]
                for o, qs in ds.prompts.items()
            },
        )
    masks: dict[str, list[np.ndarray]] = {}
    engine = session.engine
    run_orig = engine.run

    def run_and_keep(query, grounder, segmenter, **kw):  # the refined 3D masks, for the far-splat count
        r = run_orig(query, grounder, segmenter, **kw)
        masks.setdefault(query, []).append(r.mask3d)
        return r

    engine.run = run_and_keep  # type: ignore[method-assign]
    t0 = time.perf_counter()
    ev = evaluate(
        session, ds, on_query=lambda k, n, text: print(f"  [{name} {k + 1}/{n}] {text}", flush=True)
    )
    t_query = time.perf_counter() - t0
    means = engine.scene.means.detach().cpu().numpy()
    gt = np.load(root / "gaussian_ids.npy").astype(np.int64)
    name_to_id = {i["name"]: int(i["id"]) for i in json.loads((root / "instances.json").read_text())}
    far = {}
    for q in ev.queries:
        m = masks[q.query][0]
        far[q.query] = {
            "object": q.object,
            "mask": int(m.sum()),
            "far": far_splats(m, means, gt, name_to_id[q.object], args.far),
        }
    return {
        "scene": str(root),
        "gaussians": int(engine.scene.num_gaussians),
        "field_held_out_iou": quality.get("best_match_iou_mean"),
        **ceilings(engine, ds, root, gt, name_to_id),
        "field_ids": meta.get("num_ids"),
        "miou": ev.table.miou,
        "coarse_miou": ev.coarse_table.miou,
        "objects": {o.object: o.miou for o in ev.table.objects},
        "queries": [
            {
                "query": q.query,
                "object": q.object,
                "miou": q.miou,
                "coarse_miou": q.coarse_miou,
                **far[q.query],
            }
            for q in ev.queries
        ],
        "seconds": {"field": t_field, "queries": t_query},
    }


def print_report(r: dict[str, Any]) -> None:
    print(f"\nclean vs trained-like on {r['device']} (p = {r['p']}; SIMULATED grounder/segmenter/masks)")
    tracks = list(r["tracks"])
    print("\n| figure | " + " | ".join(tracks) + " |\n|---|" + "---:|" * len(tracks))
    rows = [
        ("Gaussians", lambda t: str(t["gaussians"])),
        ("field ids", lambda t: str(t["field_ids"])),
        ("field held-out IoU", lambda t: f"{t['field_held_out_iou']:.3f}"),
        ("field ceiling (exact ids rendered)", lambda t: f"{t['field_ceiling']:.3f}"),
        ("query ceiling (GT Gaussians rendered)", lambda t: f"{100 * t['query_ceiling']:.1f}"),
        ("query mIoU", lambda t: f"{100 * t['miou']:.1f}"),
        ("coarse mIoU", lambda t: f"{100 * t['coarse_miou']:.1f}"),
        ("far splats (sum over queries)", lambda t: str(sum(q["far"] for q in t["queries"]))),
    ]
    for title, fn in rows:
        print(f"| {title} | " + " | ".join(fn(r["tracks"][t]) for t in tracks) + " |")
    objs = sorted({o for t in tracks for o in r["tracks"][t]["objects"]})
    print("\n| object | " + " | ".join(tracks) + " |\n|---|" + "---:|" * len(tracks))
    for o in objs:
        vals = [r["tracks"][t]["objects"].get(o, float("nan")) for t in tracks]
        print(f"| {o} | " + " | ".join(f"{100 * v:.1f}" for v in vals) + " |")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from _bigscene import device_name, finish_report, resolve

    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dirs = prepare(args)
    report = {
        "device": device_name(resolve(args.device)),
        "p": args.p,
        "tracks": {t: run_track(t, dirs[t], args) for t in args.tracks},
    }
    return finish_report(report, t0=t0, print_report=print_report, json_path=args.json)


if __name__ == "__main__":
    raise SystemExit(main())
