"""Renderer benchmark; prints a table.

CPU: the pure-PyTorch reference on 50k Gaussians of the real Mip-NeRF 360 garden SfM cloud at 320x240
(forward, forward+backward). GPU (when CUDA is available): realm's ``render`` vs a raw
``gsplat.rasterization`` call on the same 1M-Gaussian scene at 1920x1080 (median of CUDA-event timings
after warm-up), and the torch backend vs gsplat on the GPU for information.

    python benchmarks/bench_render.py [--cpu-only] [--gpu-only] [--repeats N]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from realm.render import render
from realm.scene import Cameras, GaussianScene

_REPO = Path(__file__).resolve().parents[1]
_GARDEN_REL = Path("shared") / "data" / "garden_sfm" / "test_garden.npz"
# the data lives in the repo's sibling shared/ (or in a shared/ inside the checkout, e.g. on a device copy)
GARDEN = next(
    (p for p in (_REPO.parent / _GARDEN_REL, _REPO / _GARDEN_REL) if p.exists()), _REPO.parent / _GARDEN_REL
)
SH_C0 = 0.28209479177387814


def _nn_log_scales(points: np.ndarray, k: int = 3) -> np.ndarray:
    """log of the mean distance to the k nearest neighbours (the 3DGS initialisation).

    Without scipy: distances to a random subset of the points, rescaled by the density ratio."""
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        return _nn_log_scales_torch(points, k)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    return np.log(np.clip(dist[:, 1:].mean(1), 1e-4, None))


def _nn_log_scales_torch(points: np.ndarray, k: int, subset: int = 20_000, seed: int = 0) -> np.ndarray:
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    pts = torch.tensor(points, dtype=torch.float32, device=dev)
    m = min(subset, len(pts))
    ref = pts[torch.randperm(len(pts), generator=torch.Generator().manual_seed(seed))[:m].to(dev)]
    out = []
    for chunk in pts.split(8192):
        d = torch.cdist(chunk, ref).topk(k + 1, largest=False).values[:, 1:]
        out.append(d.mean(1))
    dist = torch.cat(out) * (m / len(pts)) ** (1.0 / 3.0)
    return np.log(np.clip(dist.cpu().numpy().astype(np.float64), 1e-4, None))


def garden_scene(n: int, *, seed: int = 0, sh_degree: int = 3) -> tuple[GaussianScene, Cameras] | None:
    """n Gaussians from the garden SfM cloud (subsampled, or jittered copies when n exceeds it),
    isotropic scales from nearest-neighbour distances, random rotations, opacity 0.5-0.9."""
    if not GARDEN.exists():
        return None
    data = np.load(GARDEN)
    pts, cols = data["means3d"].astype(np.float64), data["colors"].astype(np.float64) / 255.0
    rs = np.random.default_rng(seed)
    if n <= len(pts):
        idx = rs.choice(len(pts), n, replace=False)
        pts, cols = pts[idx], cols[idx]
    else:
        idx = rs.integers(0, len(pts), n)
        spacing = np.exp(_nn_log_scales(data["means3d"].astype(np.float64)))
        pts = pts[idx] + rs.normal(size=(n, 3)) * spacing[idx, None]
        cols = cols[idx]
    log_s = _nn_log_scales(pts)[:, None] + rs.normal(scale=0.1, size=(n, 3))
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3))
    sh[:, 0] = (cols - 0.5) / SH_C0
    sh[:, 1:] = rs.normal(scale=0.05, size=(n, k - 1, 3))
    scene = GaussianScene(
        means=torch.tensor(pts, dtype=torch.float32),
        quats=torch.tensor(rs.normal(size=(n, 4)), dtype=torch.float32),
        log_scales=torch.tensor(log_s, dtype=torch.float32),
        opacity_logits=torch.logit(torch.tensor(rs.uniform(0.5, 0.9, n), dtype=torch.float32)),
        sh=torch.tensor(sh, dtype=torch.float32),
    )
    K = data["Ks"].astype(np.float64)
    cams = Cameras(
        world_to_cam=data["viewmats"].astype(np.float64),
        fx=K[:, 0, 0],
        fy=K[:, 1, 1],
        cx=K[:, 0, 2],
        cy=K[:, 1, 2],
        width=int(data["width"]),
        height=int(data["height"]),
    )
    return scene, cams


def random_scene(n: int, *, seed: int = 0) -> tuple[GaussianScene, Cameras]:
    """Fallback when the garden file is absent: a random blob seen by one camera."""
    from realm.scene._cameras import look_at

    g = torch.Generator().manual_seed(seed)
    scene = GaussianScene(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.full((n, 3), math.log(2.0 / n ** (1 / 3))) + 0.1 * torch.randn(n, 3, generator=g),
        opacity_logits=torch.randn(n, generator=g),
        sh=0.5 * torch.randn(n, 16, 3, generator=g),
    )
    cams = Cameras(
        world_to_cam=look_at(np.array([0.0, -4.0, 0.5]), np.zeros(3)),
        fx=500,
        fy=500,
        cx=324,
        cy=210,
        width=648,
        height=420,
    )
    return scene, cams


def bench_scene(n: int) -> tuple[GaussianScene, Cameras, str]:
    got = garden_scene(n)
    if got is None:
        print(f"note: {GARDEN} absent; using a random scene instead", file=sys.stderr)
        return (*random_scene(n), "random")
    return (*got, "garden")


def _time_cpu(fn, repeats: int) -> tuple[float, float]:
    """Median wall time and median process CPU time (all threads) of ``fn``."""
    fn()  # warm-up
    ts, cs = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts), statistics.median(cs)


def _time_cuda(fn, repeats: int, warmup: int = 5, calls: int = 1) -> float:
    """Median seconds per call over ``repeats`` measurements of ``calls`` back-to-back calls each,
    between CUDA events after a full synchronisation (calls=1: the latency of a lone call, host
    overhead included; calls>1: the per-call cost of a stream of renders, as in training)."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(repeats):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        for _ in range(calls):
            fn()
        b.record()
        torch.cuda.synchronize()
        ts.append(a.elapsed_time(b) / 1000.0 / calls)
    return statistics.median(ts)


def _row(rows: list[tuple[str, str, str]], name: str, seconds: float, note: str = "") -> None:
    rows.append((name, f"{seconds * 1000:10.1f} ms", note))
    print(f"  {name:<58} {seconds * 1000:10.1f} ms  {note}", flush=True)


def _cpu_row(rows: list[tuple[str, str, str]], name: str, times: tuple[float, float]) -> None:
    wall, cpu = times
    _row(rows, name, wall, f"CPU time {cpu * 1000:.0f} ms (all threads)")


def _compare(
    rows: list[tuple[str, str, str]], raw_name: str, ours_name: str, raw, ours, repeats: int
) -> None:
    """Rows for raw gsplat vs realm, for a lone call and for 10 back-to-back calls (best of 3
    interleaved measurements each, to share any clock drift)."""
    for calls in (1, 10):
        t_raw, t_ours = [], []
        for _ in range(3):
            t_raw.append(_time_cuda(raw, repeats, calls=calls))
            t_ours.append(_time_cuda(ours, repeats, calls=calls))
        tr, to = min(t_raw), min(t_ours)
        how = "one call" if calls == 1 else f"{calls} back-to-back calls"
        _row(rows, f"raw {raw_name}, {how})", tr)
        _row(rows, f"realm {ours_name}, {how})", to, f"raw/realm = {tr / to:.3f}")


def cpu_bench(repeats: int) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    scene, cams, src = bench_scene(50_000)
    cams = cams[0].resized_to(320, 240)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"CPU ({torch.get_num_threads()} torch threads, {os.cpu_count()} cores, load average {load:.1f}), "
        f"{src} scene, 50k Gaussians, 320x240, SH degree 3"
    )

    def fwd() -> None:
        with torch.no_grad():
            render(scene, cams, backend="torch")

    _cpu_row(rows, "torch backend forward (RGB + expected depth)", _time_cpu(fwd, repeats))

    leaves = [scene.means, scene.quats, scene.log_scales, scene.opacity_logits, scene.sh]
    grad_scene = scene.replace(
        **{
            k: v.clone().requires_grad_()
            for k, v in zip(["means", "quats", "log_scales", "opacity_logits", "sh"], leaves, strict=True)
        }
    )
    feats = torch.randn(scene.num_gaussians, 16, requires_grad=True)

    def fwd_bwd() -> None:
        out = render(grad_scene, cams, backend="torch")
        (out.colors.sum() + out.depth.sum()).backward()

    def fwd_bwd_feat() -> None:
        out = render(grad_scene, cams, features=feats, backend="torch")
        (out.colors.sum() + out.features.sum() + out.depth.sum()).backward()

    _cpu_row(rows, "torch backend forward+backward (RGB + depth)", _time_cpu(fwd_bwd, repeats))
    _cpu_row(
        rows,
        "torch backend forward+backward (RGB + 16-ch features + depth)",
        _time_cpu(fwd_bwd_feat, repeats),
    )
    out = render(scene, cams, backend="torch")
    print(
        f"  visible {int(out.meta['visible'].sum())} / {scene.num_gaussians}, mean alpha {out.alpha.mean():.3f}"
    )
    return rows


def gpu_bench(repeats: int) -> list[tuple[str, str, str]]:
    from gsplat import rasterization

    rows: list[tuple[str, str, str]] = []
    dev = torch.device("cuda")
    scene, cams, src = bench_scene(1_000_000)
    scene = scene.to(dev)
    cams = cams[0].resized_to(1920, 1080)
    print(f"GPU {torch.cuda.get_device_name(0)}, {src} scene, 1M Gaussians, 1920x1080, SH degree 3")
    vm, K = cams.viewmats(dev), cams.Ks(dev)
    scales, opac = scene.scales, scene.opacities

    for mode, depth in (("RGB", "none"), ("RGB+ED", "expected")):

        def raw(mode: str = mode) -> None:
            rasterization(
                scene.means,
                scene.quats,
                scales,
                opac,
                scene.sh,
                vm,
                K,
                1920,
                1080,
                sh_degree=3,
                packed=False,
                render_mode=mode,
            )

        def ours(depth: str = depth) -> None:
            render(scene, cams, depth=depth, backend="gsplat")

        _compare(
            rows,
            f"gsplat.rasterization forward ({mode}",
            f"render(backend='gsplat') forward ({mode}",
            raw,
            ours,
            repeats,
        )

    g_scene = scene.replace(means=scene.means.clone().requires_grad_(), sh=scene.sh.clone().requires_grad_())

    def raw_fb() -> None:
        img, _, _ = rasterization(
            g_scene.means,
            g_scene.quats,
            g_scene.scales,
            g_scene.opacities,
            g_scene.sh,
            vm,
            K,
            1920,
            1080,
            sh_degree=3,
            packed=False,
            render_mode="RGB+ED",
        )
        img.sum().backward()

    def ours_fb() -> None:
        out = render(g_scene, cams, backend="gsplat")
        (out.colors.sum() + out.depth.sum()).backward()

    _compare(
        rows,
        "gsplat forward+backward (RGB+ED",
        "render(backend='gsplat') forward+backward (RGB+ED",
        raw_fb,
        ours_fb,
        repeats,
    )

    # information only: the reference backend on the GPU (smaller scene so it stays quick)
    small, scams, _ = bench_scene(200_000)
    small = small.to(dev)
    scams = scams[0].resized_to(1280, 720)
    t_t = _time_cuda(lambda: render(small, scams, backend="torch"), max(3, repeats // 5), warmup=2)
    t_g = _time_cuda(lambda: render(small, scams, backend="gsplat"), repeats)
    _row(rows, "torch backend on GPU, 200k @1280x720 forward", t_t)
    _row(rows, "gsplat backend on GPU, 200k @1280x720 forward", t_g, f"torch/gsplat = {t_t / t_g:.1f}x")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-only", action="store_true")
    ap.add_argument("--gpu-only", action="store_true")
    ap.add_argument("--repeats", type=int, default=0, help="timed runs per entry (default 3 CPU, 50 GPU)")
    args = ap.parse_args()
    rows: list[tuple[str, str, str]] = []
    if not args.gpu_only:
        rows += cpu_bench(args.repeats or 3)
    if not args.cpu_only:
        if torch.cuda.is_available():
            rows += gpu_bench(args.repeats or 50)
        else:
            print("GPU: skipped (CUDA not available)")
    print("\n| benchmark | time | note |\n|---|---:|---|")
    for name, t, note in rows:
        print(f"| {name} | {t.strip()} | {note} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
