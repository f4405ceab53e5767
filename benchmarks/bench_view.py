"""``realm view`` server render loop benchmark; prints a table.

Measures what the server does per frame (not the browser): a browser camera (wxyz, position, fov)
-> realm Cameras -> :func:`realm.view.render_frame` in a render mode -> JPEG encoding, over an orbit of
cameras around the synthetic room resampled to ``--gaussians`` Gaussians (benchmarks/_bigscene.py).
It also prints the still-frame latency the loop gives after a camera stop (the stop detection delay
plus one full-size frame) and the moving-frame size the adaptive resolution settles at.

``--latency`` (with ``--scene DIR``) runs the viewer's real render loop (:class:`ClientRenderer` on a
served :class:`Viewer`) for a stand-in browser tab that drags the camera along an orbit, sending a camera
message every 20 ms (viser's client throttle), and measures, per drag, the time from the last camera
message to the full-size frame handed to viser (stop detection + render + JPEG encoding), with the
process CPU time spent in it and the load average. ``--query`` (with ``--scene DIR``) times a query
with the SIMULATED models (evaluation tools reading ground truth) both ways: ``realm query`` as a
command (a fresh process, end to end) and the viewer's round trip (the worker-thread agent, from
the "ground" click to the answer in the panel and the full-size frame showing the selection), on a
ground-truth identity field unless ``--field`` is given.

    python benchmarks/bench_view.py [--gaussians 1000000] [--width 1920] [--height 1080] [--frames 30]
        [--device auto] [--modes selection rgb depth] [--quick] [--json OUT.json]
    python benchmarks/bench_view.py --scene DIR --width 320 --height 240 --device cpu --backend torch \
        --latency [--drags 10] --query ["the sentence"] [--field DIR]

``--raster fast reference`` measures the PyTorch rasteriser's default path and its reference walk
(``RenderConfig.cpu_fast_raster``) in one run, one row / latency run each; ``--threads N`` sets the
torch threads of the frames table (the viewer's moving-frame setting, 1, by default; the still frame
after a stop uses every core).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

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


class _Camera:
    """Stands in for a viser client's camera: the view the browser reports, and its update callbacks."""

    def __init__(self, width: int, height: int):
        self.image_width, self.image_height = width, height
        self.wxyz, self.position, self.fov = np.array([1.0, 0, 0, 0]), np.zeros(3), 1.0
        self._callbacks: list = []

    def on_update(self, fn) -> None:
        self._callbacks.append(fn)

    def send(self, wxyz: np.ndarray, position: np.ndarray, fov: float) -> None:
        """One camera message from the browser."""
        self.wxyz, self.position, self.fov = wxyz, position, fov
        for fn in self._callbacks:
            fn(self)


class _Tab:
    """Stands in for one browser tab (a viser ClientHandle): its camera, and a scene whose
    ``set_background_image`` encodes the frame as viser does (the encoding is part of the server's work)."""

    def __init__(self, width: int, height: int):
        from viser._scene_api import _encode_image_binary

        self.client_id = 1
        self.camera = _Camera(width, height)

        def set_background_image(image, format="jpeg", jpeg_quality=None):
            _encode_image_binary(image, format, jpeg_quality=jpeg_quality)

        self.scene = SimpleNamespace(set_background_image=set_background_image)


def _open_viewer(scene_dir: Path, out: Path, cfg, *, field: Path | None = None, device: str, backend: str):
    from realm.view import Viewer, ViewerConfig

    return Viewer(
        scene_dir,
        field=field,
        mllm="sim" if field is not None else None,
        cfg=ViewerConfig(port=0, out=out, render=cfg),
        device=device,
        backend=backend,
    )


def _wait_for(pred, timeout: float = 120.0, poll: float = 0.002) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(poll)
    return False


def measure_still_latency(a, cfg) -> dict:
    """Drags on the viewer's real render loop: last camera message -> full-size frame sent."""
    from realm.scene import load_scene
    from realm.view._server import ClientRenderer

    cams = load_scene(a.scene).cameras
    with tempfile.TemporaryDirectory() as tmp:
        v = _open_viewer(a.scene, Path(tmp) / "out", cfg, device=a.device, backend=a.backend)
        tab = _Tab(a.width, a.height)
        r = ClientRenderer(v, tab)
        r.start()
        full = max(a.width, a.height)
        start = view_of_camera(cams, 0)
        tab.camera.send(*start[:3])
        _wait_for(lambda: any(not m for _t, _s, m, _v in r.log))
        rows = []
        for d in range(a.drags + 1):  # the first drag warms up
            i0 = (7 * d) % len(cams)
            poses = [view_of_camera(cams, (i0 + k) % len(cams)) for k in range(2)]
            n_msg = max(2, round(a.drag_s / 0.02))
            for k in range(n_msg):  # slerp-free orbit: step between two training views
                f = k / (n_msg - 1)
                q = (1 - f) * poses[0][0] + f * poses[1][0]
                tab.camera.send(q / np.linalg.norm(q), (1 - f) * poses[0][1] + f * poses[1][1], poses[0][2])
                time.sleep(0.02)
            last = r.last_camera_update
            c0 = time.process_time()
            ok = _wait_for(lambda last=last: any(t > last and not m for t, _s, m, _v in r.log))
            c1 = time.process_time()
            if not ok:
                raise RuntimeError("no full-size frame after a drag")
            t_still = min(t for t, _s, m, _v in r.log if t > last and not m)
            moving = [s for _t, s, m, _v in r.log if m]
            if d > 0:
                rows.append(
                    {
                        "latency_s": t_still - last,
                        "cpu_s": c1 - c0,
                        "stop_delay_s": r.stop.delay,
                        "moving_side": moving[-1] if moving else full,
                        "load1": os.getloadavg()[0],
                    }
                )
            time.sleep(0.3)
        r.stopped.set()
        r.wake.set()
        v.close()
    return {
        "drags": len(rows),
        "latency_s": [x["latency_s"] for x in rows],
        "cpu_s": [x["cpu_s"] for x in rows],
        "stop_delay_s": statistics.median(x["stop_delay_s"] for x in rows),
        "moving_side": statistics.median(x["moving_side"] for x in rows),
        "load1": [x["load1"] for x in rows],
    }


def measure_query(a, cfg) -> dict:
    """``realm query`` (a fresh process) vs the viewer's query round trip, same scene, field, query."""
    from realm.view._query import ground_truth_field
    from realm.view._server import ClientRenderer

    prompts = json.loads((a.scene / "prompts.json").read_text())
    sentence = a.query if isinstance(a.query, str) else next(iter(prompts.values()))["explicit"][0]
    with tempfile.TemporaryDirectory() as tmp:
        field = a.field or ground_truth_field(a.scene, Path(tmp) / "field")
        cmd = [sys.executable, "-m", "realm.cli", "query", str(a.scene), sentence, "--field", str(field)]
        cmd += ["--mllm", "sim", "--out", str(Path(tmp) / "q"), "--device", a.device, "--backend", a.backend]
        cli = []
        for _ in range(a.query_repeats):
            t0 = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True)
            cli.append(time.perf_counter() - t0)
            if done.returncode != 0:
                raise RuntimeError(f"realm query failed: {done.stderr.strip().splitlines()[-1:]}")
        agent_cli = json.loads((Path(tmp) / "q" / "result.json").read_text())["timings_s"]["total"]
        v = _open_viewer(
            a.scene, Path(tmp) / "out", cfg, field=Path(field), device=a.device, backend=a.backend
        )
        v.agent()  # opened at start-up by the viewer (warm_up), before anyone can type
        tab = _Tab(a.width, a.height)
        r = ClientRenderer(v, tab)
        v.renderers[tab.client_id] = r
        r.start()
        cams = v.cameras
        tab.camera.send(*view_of_camera(cams, 0)[:3])
        full = max(a.width, a.height)
        _wait_for(lambda: any(not m for _t, _s, m, _v in r.log))
        trips, agent_s = [], []
        for _ in range(a.query_repeats):
            v.state.clear()
            v.redraw()
            _wait_for(lambda: r._drawn is not None and r._drawn[2] == v.state.version)
            t0 = time.monotonic()
            v.gui.start_query(sentence)
            _wait_for(lambda: not v.gui.query_busy.is_set(), timeout=600)
            ver = v.state.version
            _wait_for(
                lambda ver=ver: (
                    r._drawn is not None and r._drawn[2] >= ver and r._drawn[4] == full and not r._drawn[5]
                )
            )
            t_shown = max(t for t, _s, m, _v in r.log if not m)
            trips.append(t_shown - t0)
            agent_s.append(v.gui.answer.seconds)
            if not v.gui.answer.found:
                raise RuntimeError(f"the viewer's query found nothing: {v.gui.answer.message}")
        r.stopped.set()
        r.wake.set()
        v.close()
    return {
        "query": sentence,
        "cli_s": cli,
        "cli_agent_s": agent_cli,
        "viewer_round_trip_s": trips,
        "viewer_agent_s": agent_s,
        "load1": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--frames", type=int, default=30, help="timed frames per mode (after warm-up)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--backend", default="auto")
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["selection", "rgb", "depth"],
        help="also: identity (the instance-id map)",
    )
    ap.add_argument(
        "--scene", type=Path, default=None, help="a scene folder instead (its own Gaussians and cameras)"
    )
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run (20k Gaussians, 160x120)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--latency", action="store_true", help="still-frame latency of the real render loop")
    ap.add_argument("--drags", type=int, default=10, help="timed drags of --latency (after one warm-up)")
    ap.add_argument("--drag-s", type=float, default=0.6, help="length of each drag (s)")
    ap.add_argument(
        "--query", nargs="?", const=True, default=None, help="time a query: realm query vs the viewer"
    )
    ap.add_argument(
        "--field", type=Path, default=None, help="identity field of --query (default: ground truth)"
    )
    ap.add_argument("--query-repeats", type=int, default=2)
    ap.add_argument(
        "--raster",
        nargs="+",
        choices=["fast", "reference"],
        default=["fast"],
        help="PyTorch rasteriser path(s) to measure, one table row / latency run each",
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads of the frames table (default: the viewer's)"
    )
    a = ap.parse_args(argv)
    if (a.latency or a.query) and a.scene is None:
        ap.error("--latency and --query need --scene DIR")
    if a.quick:
        a.gaussians, a.width, a.height, a.frames, a.warmup = 20_000, 160, 120, 3, 1
    dev = resolve(a.device)
    segments = None  # per-Gaussian ids of the identity mode: the scene's instance ids, else the ground truth
    if a.scene is not None:
        scene, cams, source, selection = _load_scene(a.scene, a.frames + a.warmup, dev)
        ids = scene.attributes.get("instance_id")
        segments = ids.reshape(-1) if ids is not None else None
    else:
        big = build_big_scene(
            a.gaussians, num_train=1, num_test=a.frames + a.warmup, width=a.width, height=a.height, device=dev
        )
        scene, cams, source = big.scene, big.test, f"{big.source} ({big.seconds:.1f} s)"
        objects = big.object_ids
        selection = (big.gt_ids == objects[0]) if objects else torch.zeros(len(scene), dtype=torch.bool)
        segments = big.gt_ids
    base = RenderConfig(max_side=max(a.width, a.height), backend=a.backend)
    enc_name, encode = _encoder()
    views = [view_of_camera(cams, i) for i in range(len(cams))]
    print(
        f"device: {device_name(dev)}; scene: {source}; JPEG: {enc_name}; load average {os.getloadavg()[0]:.1f}"
    )
    rows = []
    for raster, mode in ((r, m) for r in a.raster for m in a.modes):
        cfg = replace(base, cpu_fast_raster=raster == "fast")
        if a.threads is not None:
            cfg = replace(cfg, cpu_threads=a.threads)
        render_s, total_s, cpu_s = [], [], []
        for k, (wxyz, pos, fov, _aspect) in enumerate(views):
            _sync(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            cam = camera_from_view(wxyz, pos, fov, a.width, a.height)
            frame = render_frame(scene, cam, mode=mode, selection=selection, segments=segments, cfg=cfg)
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
                "raster": raster,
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
    threads = a.threads if a.threads is not None else base.cpu_threads
    print(
        f"\nrealm view render loop, {len(scene):,} Gaussians, {a.width}x{a.height}, median of {a.frames} frames"
        f" ({threads} torch thread(s) on the CPU)\n"
    )
    print(
        "| raster | mode | render ms | render+JPEG ms | process CPU ms | fps (render) | fps (loop) | still frame after stop (s) | moving side (px) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['raster']} | {r['mode']} | {r['render_ms']:.1f} | {r['loop_ms']:.1f} | {r['cpu_ms']:.1f} | {r['fps_render']:.1f} | "
            f"{r['fps_loop']:.1f} | {r['still_latency_s']:.3f} | {r['moving_side']} |"
        )
    extra = {}
    cfg = replace(base, cpu_fast_raster=a.raster[0] == "fast")
    for raster in a.raster if a.latency else []:
        lat = extra["still" if raster == a.raster[0] else f"still_{raster}"] = measure_still_latency(
            a, replace(base, cpu_fast_raster=raster == "fast")
        )
        print(
            f"\nstill frame after a camera stop, viewer render loop, {raster} rasteriser ({lat['drags']} drags, a "
            f"camera message every 20 ms; stop delay {1e3 * lat['stop_delay_s']:.0f} ms; moving frames "
            f"{lat['moving_side']} px)\n"
        )
        print("| | median | min | max |\n|---|---|---|---|")
        for key, name in (("latency_s", "last camera message -> full frame sent (s)"), ("cpu_s", "process CPU (s)"), ("load1", "load average (1 min)")):  # fmt: skip
            xs = lat[key]
            print(f"| {name} | {statistics.median(xs):.3f} | {min(xs):.3f} | {max(xs):.3f} |")
    if a.query:
        q = extra["query"] = measure_query(a, cfg)
        print(f"\nquery {q['query']!r} with the SIMULATED models (load average {q['load1']:.1f})\n")
        print("| | run 1 | later runs (median) |\n|---|---|---|")
        for key, name in (("cli_s", "`realm query` (fresh process, end to end) (s)"), ("viewer_round_trip_s", "viewer: click -> answer and frame shown (s)"), ("viewer_agent_s", "viewer: the agent's query (s)")):  # fmt: skip
            xs = q[key]
            later = f"{statistics.median(xs[1:]):.2f}" if len(xs) > 1 else "-"
            print(f"| {name} | {xs[0]:.2f} | {later} |")
        print(f"\n`realm query`'s own query time (result.json timings total): {q['cli_agent_s']:.2f} s")
    if a.json is not None:
        write_json(
            a.json,
            {
                "device": device_name(dev),
                "gaussians": len(scene),
                "width": a.width,
                "height": a.height,
                "rows": rows,
                **extra,
            },
        )
    return 0


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    raise SystemExit(main())
