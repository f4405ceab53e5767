"""Synthetic-scene generation benchmark: ``generate_scene`` + ``write_scene`` (render every view, write
the folder) for the ``small`` and ``default`` presets, wall and CPU time per stage.

CPU (the 2-core development machine):
    python benchmarks/bench_synth.py --device cpu
GPU (gsplat backend, checks that its ground truth agrees with the torch backend's on a few views):
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_synth.py --device cuda
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def timed(fn, *args, **kwargs):
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return out, time.perf_counter() - t, time.process_time() - c


def agreement(a: Path, b: Path, names: list[str]) -> float:
    """Mean fraction of pixels whose GT ids agree between two written folders."""
    from realm.sim import load_ground_truth

    ga, gb = load_ground_truth(a), load_ground_truth(b)
    return float(np.mean([(ga.id_map(n) == gb.id_map(n)).mean() for n in names]))


def main(argv: list[str] | None = None) -> int:
    from realm._util import resolve_device
    from realm.sim import SynthConfig, generate_scene, write_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "default"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--json", type=Path, default=None, help="also write the report here")
    args = ap.parse_args(argv)
    dev = resolve_device(args.device)
    report = {"device": str(dev), "torch_threads": torch.get_num_threads(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            cfg = SynthConfig.preset(preset, seed=args.seed)
            synth, gen_wall, gen_cpu = timed(generate_scene, cfg)
            out = Path(tmp) / preset
            _, wr_wall, wr_cpu = timed(
                write_scene, synth, out, render_backend=args.backend, device=str(dev), progress=False
            )
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
            run = {
                "preset": preset,
                "gaussians": synth.gaussians.num_gaussians,
                "views": len(synth.cameras),
                "resolution": [cfg.width, cfg.height],
                "generate_s": round(gen_wall, 2),
                "write_s": round(wr_wall, 2),
                "write_cpu_s": round(wr_cpu, 2),
                "total_s": round(gen_wall + wr_wall, 2),
                "folder_mb": round(size / 2**20, 1),
            }
            if dev.type == "cuda" and preset == args.presets[0]:
                small = SynthConfig.preset(preset, seed=args.seed, num_train_views=6, num_test_views=2)
                s2 = generate_scene(small)
                write_scene(s2, Path(tmp) / "gpu", render_backend=args.backend, device="cuda", progress=False)
                write_scene(s2, Path(tmp) / "cpu", render_backend="torch", device="cpu", progress=False)
                run["gt_agreement_gpu_vs_torch"] = round(
                    agreement(Path(tmp) / "gpu", Path(tmp) / "cpu", list(s2.cameras.names)), 5
                )
            report["runs"].append(run)
            print(json.dumps(run))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
