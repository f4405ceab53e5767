"""Launch realm.sim's latency-faithful OpenAI-compatible test server (an EVALUATION TOOL).

It answers grounding requests like realm.sim's simulated grounder, from the ground truth of a synthetic
scene, for the views an evaluation client registers with it (``realm.sim._server.ServedSimGrounder``
does), with vLLM-like latency: ``--latency`` seconds per call, ``--concurrency`` batch slots with
queueing, ``--jitter``, and ``--tail-rate`` of the replies ``--tail-factor`` times slower (seeded).
See ``realm/sim/_server.py``'s docstring for what it models and how it identifies a view.

    python benchmarks/latency_server.py SCENE_DIR [--port 8000] [--latency 1.5] [--concurrency 16]

SCENE_DIR holds ``instances.json`` and ``prompts.json`` (the output of ``realm synth``). The first line
on stdout is the server's base URL; it serves until interrupted (SIGINT / SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

from realm.errors import RealmError  # noqa: E402
from realm.sim._server import LatencyConfig, LatencyServer, ServerConfig, ground_truth_server  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    d, lat = ServerConfig(), LatencyConfig()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="folder with instances.json and prompts.json")
    ap.add_argument("--model", default=d.model, help="served model name (also picks the box frame)")
    ap.add_argument("--host", default=d.host, help="address to bind (default: loopback only)")
    ap.add_argument("--port", type=int, default=8000, help="port (0: any free port)")
    ap.add_argument("--latency", type=float, default=lat.latency_s, help="service seconds per call")
    ap.add_argument("--concurrency", type=int, default=lat.concurrency, help="batch slots (rest queue)")
    ap.add_argument("--jitter", type=float, default=lat.jitter, help="relative +- jitter of a call")
    ap.add_argument("--tail-rate", type=float, default=lat.tail_rate, help="share of slow replies")
    ap.add_argument("--tail-factor", type=float, default=lat.tail_factor, help="slow replies: x slower")
    ap.add_argument("--seed", type=int, default=0, help="seed of the latency draws and the grounder")
    ap.add_argument("--p", type=float, default=0.3, help="simulated grounder's wrong-answer probability")
    ap.add_argument("--max-pixels", type=int, default=d.max_pixels, help="server processor's max_pixels")
    ap.add_argument("--max-model-len", type=int, default=d.max_model_len, help="prompt + completion limit")
    ap.add_argument("--limit-images", type=int, default=d.limit_images, help="images per request")
    return ap.parse_args(argv)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def build_server(args: argparse.Namespace) -> LatencyServer:
    """The server the options describe (not started); RealmError / OSError / ValueError on bad input."""
    instances = json.loads((args.scene / "instances.json").read_text())
    prompts = json.loads((args.scene / "prompts.json").read_text())
    lat = LatencyConfig(
        latency_s=args.latency,
        jitter=args.jitter,
        tail_rate=args.tail_rate,
        tail_factor=args.tail_factor,
        concurrency=args.concurrency,
        seed=args.seed,
    )
    cfg = ServerConfig(
        model=args.model,
        host=args.host,
        port=args.port,
        latency=lat,
        max_pixels=args.max_pixels,
        max_model_len=args.max_model_len,
        limit_images=args.limit_images,
    )
    return ground_truth_server(instances, prompts, cfg, p=args.p, seed=args.seed)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        server = build_server(args)
    except (OSError, ValueError, RealmError) as e:
        print(f"latency_server: error: {e}", file=sys.stderr)
        return 1
    lat = server.cfg.latency
    signal.signal(signal.SIGTERM, _interrupt)
    print(server.base_url, flush=True)
    print(
        f"simulated grounder (evaluation tool, p={args.p:g}) served as {args.model!r}: {lat.latency_s:g} s "
        f"per call, {lat.concurrency} slots, jitter {lat.jitter:g}, {lat.tail_rate:.0%} x{lat.tail_factor:g}",
        file=sys.stderr,
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
