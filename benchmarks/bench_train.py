"""``realm train`` on the GPU: the synthetic scene (7k steps) and the real captures (30k, scored at 7k too).

Runs the trainings as parallel processes on one GPU (each one's time is therefore an upper bound of its
time alone), then ``realm info`` and ``realm render`` on the trained captures, and prints a table::

    python benchmarks/bench_train.py --data ../shared/data --out /tmp/bench_train [--steps-scale 0.01]

``--fox-images`` points at a downscaled copy of fox's images (the trainer rescales its cameras).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path


def _run(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True, help="folder holding cup_colmap/ and fox/")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps-scale", type=float, default=1.0, help="multiply every step count (smoke runs)")
    ap.add_argument("--fox-images", type=Path, default=None, help="images folder to use for fox")
    ap.add_argument("--fox-data-factor", type=int, default=1)
    ap.add_argument("--strategy", default="default")
    ap.add_argument(
        "--time-limit", type=float, default=None, help="seconds; then the trainings are interrupted"
    )
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    realm = [sys.executable, "-m", "realm.cli"]

    def steps(n: int) -> int:
        return max(10, round(n * args.steps_scale))

    t0 = time.perf_counter()
    subprocess.run([*realm, "synth", str(out / "synth_scene"), "--overwrite", "--device", "cuda"], check=True)
    synth_s = time.perf_counter() - t0
    common = ["--device", "cuda", "--overwrite", "--log-every", "100", "--strategy", args.strategy]
    jobs = {
        "synth": [
            *realm,
            "train",
            str(out / "synth_scene"),
            "--out",
            str(out / "synth"),
            "--steps",
            str(steps(7000)),
        ],
        "cup_colmap": [
            *realm,
            "train",
            str(args.data / "cup_colmap"),
            "--out",
            str(out / "cup"),
            "--steps",
            str(steps(30000)),
            "--eval-steps",
            str(steps(7000)),
            str(steps(30000)),
        ],
        "fox": [
            *realm,
            "train",
            str(args.data / "fox"),
            "--out",
            str(out / "fox"),
            "--steps",
            str(steps(30000)),
            "--eval-steps",
            str(steps(7000)),
            str(steps(30000)),
            "--data-factor",
            str(args.fox_data_factor),
        ],
    }
    if args.fox_images is not None:
        jobs["fox"] += ["--images", str(args.fox_images)]
    procs = {k: _run([*v, *common], out / f"{k}.log") for k, v in jobs.items()}
    deadline = None if args.time_limit is None else time.perf_counter() + args.time_limit
    rc = {}
    for k, p in procs.items():
        try:
            rc[k] = p.wait(None if deadline is None else max(1.0, deadline - time.perf_counter()))
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)  # like Ctrl-C: the last checkpoint and evaluation stay
            rc[k] = p.wait()
    wall = time.perf_counter() - t0
    for k in ("cup", "fox"):
        if (out / k / "cameras.json").is_file():
            with (out / f"{k}_info.txt").open("w") as f:
                subprocess.run([*realm, "info", str(out / k)], stdout=f, stderr=subprocess.STDOUT)
            with (out / f"{k}_render.txt").open("w") as f:
                subprocess.run(
                    [*realm, "render", str(out / k), "--view", "1", "--out", str(out / f"{k}_render.png")],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                )
    print(
        f"synth scene written in {synth_s:.1f} s; all trainings (in parallel) done in {wall:.0f} s; rc {rc}"
    )
    print("| run | step | train s | Gaussians | peak GiB | test PSNR | test SSIM |")
    print("|---|---|---|---|---|---|---|")
    for k, d in (("synth", "synth"), ("cup_colmap", "cup"), ("fox", "fox")):
        f = out / d / "train.json"
        if not f.is_file():
            print(f"| {k} | failed (see {k}.log) | | | | | |")
            continue
        rep = json.loads(f.read_text())
        for e in rep["evaluations"]:
            print(
                f"| {k} | {e['step']} | {e['train_time_s']:.0f} | {e['num_gaussians']} | "
                f"{e['peak_memory_gib'] or 0:.2f} | {e['psnr']:.2f} | {e['ssim']:.4f} |"
            )
        print(
            f"<!-- {k}: {rep['device']}, {rep['resolution']}, {rep['num_train_views']} train / {rep['num_test_views']} test -->"
        )
    return 0 if all(v == 0 for v in rc.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
