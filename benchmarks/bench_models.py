"""Local model adapter benchmark (SAM box segmenter, SAM automatic masks, Qwen2.5-VL grounder); prints a table.

Without ``--sam-dir`` a RANDOMLY initialised SAM ViT-B (the real architecture and input size, 1024) is
built and saved to a temporary directory, so timings are realistic while masks are garbage (the AMG rows
therefore also run with every filter off, the worst case). Qwen is timed only with ``--qwen-dir`` (a real
local checkpoint; nothing is downloaded).

    python benchmarks/bench_models.py [--device cuda] [--dtype float16] [--sam-dir DIR] [--qwen-dir DIR]
        [--repeats N] [--points-per-side 32] [--image-wh 1024 768]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from realm._util import resolve_device
from realm.models import QwenVLGrounder, SamAutomaticMaskGenerator, SamBoxSegmenter


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Median wall seconds of ``fn`` over ``repeats`` runs (after one warm-up run)."""
    fn()
    out = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def _test_image(w: int, h: int, seed: int = 0) -> np.ndarray:
    """Smooth colour blobs plus noise (uint8 RGB)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.zeros((h, w, 3), np.float32)
    for _ in range(12):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.25) * max(w, h)
        img += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None] * rng.uniform(0, 255, 3)
    img += rng.normal(0, 8, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _random_sam_vit_b(path: Path) -> Path:
    from transformers import SamConfig, SamModel

    torch.manual_seed(0)
    SamModel(SamConfig()).eval().save_pretrained(path)  # SamConfig() defaults: ViT-B, 1024 input
    return path


def bench_sam(args: argparse.Namespace, device: torch.device, rows: list[tuple[str, str]]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        sam_dir = args.sam_dir or _random_sam_vit_b(Path(tmp) / "sam_vit_b_random")
        seg = SamBoxSegmenter(sam_dir, device=device, dtype=args.dtype)
    w, h = args.image_wh
    images = [_test_image(w, h, seed=s) for s in range(args.repeats + 1)]
    tag = f"{seg.name} {args.dtype} {w}x{h}"

    calls = [0]

    def encode_new():  # a fresh cache key every call: always runs the image encoder
        calls[0] += 1
        seg.image_state(images[calls[0] % len(images)], image_key=f"bench-{calls[0]}")

    rows.append((f"SAM image encoder ({tag})", f"{_time(encode_new, device, args.repeats) * 1e3:.1f} ms"))
    img = images[0]
    seg.segment(img, (10, 10, 200, 200), image_key="cached")
    boxes = [(50 + 20 * i, 40 + 10 * i, 300 + 20 * i, 260 + 15 * i) for i in range(16)]
    t1 = _time(lambda: seg.segment(img, boxes[0], image_key="cached"), device, args.repeats)
    rows.append(("SAM box -> mask, cached embedding (1 box)", f"{t1 * 1e3:.1f} ms"))
    t16 = _time(lambda: seg.segment_boxes(img, boxes, image_key="cached"), device, args.repeats)
    rows.append(("SAM box -> mask, cached embedding (16 boxes, 1 call)", f"{t16 * 1e3:.1f} ms"))

    n = args.points_per_side
    amg = SamAutomaticMaskGenerator(seg, points_per_side=n)
    t = _time(lambda: amg.generate(img, image_key="cached"), device, max(1, args.repeats // 2))
    rows.append(
        (
            f"SAM AMG {n}x{n} points, default filters ({len(amg.generate(img, image_key='cached'))} masks)",
            f"{t:.2f} s",
        )
    )
    worst = SamAutomaticMaskGenerator(
        seg, points_per_side=n, pred_iou_thresh=0.0, stability_score_thresh=0.0, min_mask_region_area=100
    )
    t = _time(lambda: worst.generate(img, image_key="cached"), device, 1)
    rows.append((f"SAM AMG {n}x{n} points, no filters + region cleanup", f"{t:.2f} s"))


def bench_qwen(args: argparse.Namespace, device: torch.device, rows: list[tuple[str, str]]) -> None:
    g = QwenVLGrounder(
        args.qwen_dir, device=device, dtype=args.qwen_dtype, max_new_tokens=args.max_new_tokens
    )
    w, h = args.image_wh
    img = _test_image(w, h, seed=7)
    t = _time(lambda: g.ground(img, "the brightest blob"), device, args.repeats)
    res = g.ground(img, "the brightest blob")
    rows.append(
        (f"Qwen ground() ({g.name}, {g.dtype}, {w}x{h} -> {res.extra.get('input_wh')})", f"{t:.2f} s")
    )
    rows.append(("  reply", repr(res.raw_text[:120])))
    rows.append(("  parsed", f"found={res.found} box={res.box_xyxy} error={res.error}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="float32", help="SAM weights dtype")
    ap.add_argument(
        "--sam-dir", type=Path, default=None, help="real SAM/SAM 2 checkpoint (default: random ViT-B)"
    )
    ap.add_argument("--qwen-dir", type=Path, default=None, help="real Qwen2.5-VL checkpoint (default: skip)")
    ap.add_argument("--qwen-dtype", default="auto")
    ap.add_argument("--max-new-tokens", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--points-per-side", type=int, default=32)
    ap.add_argument("--image-wh", type=int, nargs=2, default=(1024, 768))
    args = ap.parse_args()
    device = resolve_device(args.device)
    rows: list[tuple[str, str]] = []
    bench_sam(args, device, rows)
    if args.qwen_dir is not None:
        bench_qwen(args, device, rows)
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU ({torch.get_num_threads()} threads)"
    )
    print(f"device: {name}, torch {torch.__version__}")
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


if __name__ == "__main__":
    main()
