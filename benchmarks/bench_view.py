"""``realm view`` server render loop benchmark; prints a table.

Measures what the server does per frame (not the browser): a browser camera (wxyz, position, fov)
-> realm Cameras -> :func:`realm.view.render_frame` in a render mode -> JPEG encoding, over an orbit of
cameras around the synthetic room resampled to ``--gaussians`` Gaussians (benchmarks/_bigscene.py).
It also prints the still-frame latency the loop gives after a camera stop (the stop detection delay
plus one full-size frame) and the moving-frame size the adaptive resolution settles at.

    python benchmarks/bench_view.py [--gaussians 1000000] [--width 1920] [--height 1080] [--frames 30]
        [--device auto] [--modes selection rgb depth] [--quick] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bigscene import _sync, build_big_scene, device_name, resolve, write_json  # noqa: E402
from realm.view._render import (  # noqa: E402
    AdaptiveResolution,
    RenderConfig,
    camera_from_view,
    frame_size,
    render_frame,
    view_of_camera,
)


def _encoder():
    """(name, fn(image) -> bytes): the JPEG encoder the server path uses (OpenCV when present)."""
    try:
        import cv2

        return "opencv", lambda im, q: cv2.imencode(".jpg", im[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])[1]
    except ImportError:
        from PIL import Image

        def pil(im: np.ndarray, q: int) -> bytes:
            buf = io.BytesIO()
            Image.fromarray(im).save(buf, format="JPEG", quality=q)
            return buf.getvalue()

        return "pillow", pil


def _load_scene(path: Path, frames: int, dev: torch.device):
    """(Gaussians, ``frames`` of its cameras evenly spaced, description, a selection) of a scene folder."""
    from realm.scene import load_scene

    loaded = load_scene(path)
    scene = loaded.gaussians.to(dev)
    cams = loaded.cameras[np.linspace(0, len(loaded.cameras) - 1, frames).round().astype(int)]
    ids = scene.attributes.get("instance_id")
    selection = (
        (ids.reshape(-1) == ids.max()) if ids is not None else torch.zeros(len(scene), dtype=torch.bool)
    )
    return scene, cams, f"{path.name} ({len(scene):,} Gaussians, its own cameras)", selection


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--frames", type=int, default=30, help="timed frames per mode (after warm-up)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--modes", nargs="+", default=["selection", "rgb", "depth"])
    ap.add_argument(
        "--scene", type=Path, default=None, help="a scene folder instead (its own Gaussians and cameras)"
    )
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run (20k Gaussians, 160x120)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.quick:
        a.gaussians, a.width, a.height, a.frames, a.warmup = 20_000, 160, 120, 3, 1
    dev = resolve(a.device)
    if a.scene is not None:
        scene, cams, source, selection = _load_scene(a.scene, a.frames + a.warmup, dev)
    else:
        big = build_big_scene(
            a.gaussians, num_train=1, num_test=a.frames + a.warmup, width=a.width, height=a.height, device=dev
        )
        scene, cams, source = big.scene, big.test, f"{big.source} ({big.seconds:.1f} s)"
        objects = big.object_ids
        selection = (big.gt_ids == objects[0]) if objects else torch.zeros(len(scene), dtype=torch.bool)
    cfg = RenderConfig(max_side=max(a.width, a.height), backend=a.backend)
    enc_name, encode = _encoder()
    views = [view_of_camera(cams, i) for i in range(len(cams))]
    print(f"device: {device_name(dev)}; scene: {source}; JPEG: {enc_name}")
    rows = []
    for mode in a.modes:
        render_s, total_s, cpu_s = [], [], []
        for k, (wxyz, pos, fov, _aspect) in enumerate(views):
            _sync(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            cam = camera_from_view(wxyz, pos, fov, a.width, a.height)
            frame = render_frame(scene, cam, mode=mode, selection=selection, cfg=cfg)  # ends on the host
            t1 = time.perf_counter()
            encode(frame.image, cfg.jpeg_quality)
            t2, c2 = time.perf_counter(), time.process_time()
            if k >= a.warmup:
                render_s.append(t1 - t0)
                total_s.append(t2 - t0)
                cpu_s.append(c2 - c0)
        med_r, med_t = statistics.median(render_s), statistics.median(total_s)
        # the adaptive moving resolution that the measured full-size time implies (time ~ pixels)
        adapt = AdaptiveResolution(cfg)
        side = max(a.width, a.height)
        for _ in range(20):
            s = adapt.moving_side(side)
            w, h = frame_size(a.width / a.height, s)
            adapt.update(s, med_r * (w * h) / (a.width * a.height))
        rows.append(
            {
                "mode": mode,
                "render_ms": 1e3 * med_r,
                "loop_ms": 1e3 * med_t,
                "cpu_ms": 1e3 * statistics.median(cpu_s),
                "fps_render": 1.0 / med_r,
                "fps_loop": 1.0 / med_t,
                "still_latency_s": cfg.still_after_s + med_t,
                "moving_side": adapt.moving_side(side),
            }
        )
    print(
        f"\nrealm view render loop, {len(scene):,} Gaussians, {a.width}x{a.height}, median of {a.frames} frames\n"
    )
    print(
        "| mode | render ms | render+JPEG ms | process CPU ms | fps (render) | fps (loop) | still frame after stop (s) | moving side (px) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['mode']} | {r['render_ms']:.1f} | {r['loop_ms']:.1f} | {r['cpu_ms']:.1f} | {r['fps_render']:.1f} | "
            f"{r['fps_loop']:.1f} | {r['still_latency_s']:.3f} | {r['moving_side']} |"
        )
    if a.json is not None:
        write_json(
            a.json,
            {
                "device": device_name(dev),
                "gaussians": len(scene),
                "width": a.width,
                "height": a.height,
                "rows": rows,
            },
        )
    return 0


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    raise SystemExit(main())
