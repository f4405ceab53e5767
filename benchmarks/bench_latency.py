"""End-to-end query latency against a latency-faithful MLLM server: wall time, MLLM calls, rounds per query.

What a user waits for with real models is the number of *sequential* MLLM rounds times the server's
latency, plus SAM, plus realm's own work between rounds. This script measures exactly that on
realm.sim's synthetic room (``--preset default``: 10 objects, ~55k Gaussians, 120 training views at
320x240) with:

* the MLLM: realm.sim's latency server (``benchmarks/latency_server.py``, an EVALUATION TOOL: the
  simulated grounder at ``--p`` answering from ground truth) started as a separate process on
  127.0.0.1 with ``--latency`` s per call (1.5), ``--concurrency`` batch slots (16) with queueing,
  ``--jitter`` (0.1) and ``--tail-rate`` (10 %) of replies ``--tail-factor`` (3x) slower, asked through
  realm's real :class:`~realm.models.OpenAIGrounder` over HTTP (``ServedSimGrounder`` registers each
  view's ground truth with the server first: a few ms per view);
* SAM: realm.sim's simulated segmenter taking ``--sam-latency`` s (0.05) per call;
* realm: ``QueryEngine.run`` with the default ``QueryConfig`` (as ``realm query``), on an identity field
  built from ground truth (``bench_query.gt_field``: no training, so the script starts in seconds),
  the views a query can ask rendered once per field before the first timed query
  (``QueryEngine.prepare``: the candidate views at both scales; ``--warm closeups``: and every field
  id's close-ups, so a query renders nothing).

Per query it prints the wall time, realm's own time (``ours_total``: everything but the MLLM, SAM and
the ground-truth renders the simulated models need), the ground-truth renders (evaluation overhead a
real session does not have; "wall - oracle" leaves them out), the MLLM calls, the sequential MLLM rounds
(from :class:`realm.models._accounting.QueryAccounting`: calls whose issue-to-answer intervals overlap
form one round) with each round's span (issue of its first call to the answer of its last: the slowest
reply decides it), SAM calls, the tokens the server reported and whether the answer was the target; then
the medians and the bound ``(rounds x latency + ours_total) x 1.1``. ``--prepare both`` runs each query
without and then with the next stage's views rendered while a round is in flight
(``QueryConfig.prepare_next``; the order alternates query by query), so both are measured under the
same load; the columns "local+verify views" (their renders on the critical path) and "prepared used /
discarded" (renders done in the preparation thread) show where the time went. ``--tail`` switches the
slow-tail rule (``QueryConfig.drop_tail``: once ``tail_quorum`` of a round's replies are in and the
outstanding calls have run ``tail_grace`` times the median latency so far, they are dropped; on by
default here, off in ``QueryConfig``; ``--tail-global off`` keeps it to the local and verification
rounds); ``--tail both`` pairs runs without and with it like ``--prepare both``; the column "local
round s" is the span of the last round (the local one). realm keeps as many requests in flight as the
server has batch slots (``--realm-concurrency`` to change).

    python benchmarks/bench_latency.py                      # CPU or CUDA (auto), the defaults above
    python benchmarks/bench_latency.py --quick              # small scene, 0.2 s per call (smoke test)
    python benchmarks/bench_latency.py --prepare both       # with and without the overlap, paired
    python benchmarks/bench_latency.py --tail both          # with and without the slow-tail rule, paired
    source .gpu/setup.sh && PYTHONPATH=src:$PYTHONPATH python benchmarks/bench_latency.py   # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE))
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import torch  # noqa: E402

from _bigscene import (  # noqa: E402
    BigScene,
    _sync,
    build_big_scene,
    device_name,
    print_table,
    render_backend,
    resolve,
    write_json,
)

MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"
"""The served model name (picks the qwen2.5 box frame: absolute pixels of the image as sent)."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto", help="'auto' (cuda if available), 'cuda', 'cpu'")
    ap.add_argument("--backend", default="auto", help="render backend: auto, gsplat, torch")
    ap.add_argument("--preset", default="default", help="realm.sim preset of the synthetic room")
    ap.add_argument("--views", type=int, default=None, help="training views (default: the preset's)")
    ap.add_argument(
        "--gaussians",
        type=int,
        default=None,
        help="resample the room to this many Gaussians (benchmarks/_bigscene.py; default: as generated)",
    )
    ap.add_argument("--queries", type=int, default=10, help="timed queries (explicit prompts, by object)")
    ap.add_argument("--latency", type=float, default=1.5, help="MLLM service seconds per call")
    ap.add_argument("--concurrency", type=int, default=16, help="the MLLM server's batch slots")
    ap.add_argument("--jitter", type=float, default=0.1, help="relative +- jitter of an MLLM call")
    ap.add_argument("--tail-rate", type=float, default=0.1, help="share of slow MLLM replies")
    ap.add_argument("--tail-factor", type=float, default=3.0, help="slow replies are this many times slower")
    ap.add_argument("--sam-latency", type=float, default=0.05, help="simulated SAM seconds per call")
    ap.add_argument("--p", type=float, default=0.3, help="simulated grounder's wrong-answer probability")
    ap.add_argument(
        "--realm-concurrency",
        type=int,
        default=None,
        help="realm's requests in flight (default: the server's --concurrency, as the README advises; "
        "QueryConfig's default is 8)",
    )
    ap.add_argument(
        "--warm",
        choices=["candidates", "closeups"],
        default="candidates",
        help="what QueryEngine.prepare renders before the first timed query: the candidate views at both "
        "scales, or those and every field id's close-ups (a query then renders nothing)",
    )
    ap.add_argument("--image-format", choices=["jpeg", "png"], default="jpeg", help="encoding of sent views")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--no-fold",
        action="store_true",
        help="verification as a round of its own (QueryConfig.fold_verification)",
    )
    ap.add_argument(
        "--prepare",
        choices=["on", "off", "both"],
        default="on",
        help="render the next stage's views while a round is in flight (QueryConfig.prepare_next); "
        "'both': each query without, then with it (a paired comparison under the same load)",
    )
    ap.add_argument(
        "--tail",
        choices=["on", "off", "both"],
        default="on",
        help="end the local round without its slow tail (QueryConfig.drop_tail); 'both': paired as --prepare",
    )
    ap.add_argument(
        "--tail-global",
        choices=["on", "off"],
        default="on",
        help="with --tail on, the global round drops its slow tail too (QueryConfig.drop_tail_global)",
    )
    ap.add_argument("--tail-quorum", type=float, default=None, help="QueryConfig.tail_quorum (default: its)")
    ap.add_argument("--tail-grace", type=float, default=None, help="QueryConfig.tail_grace (default: its)")
    ap.add_argument("--quick", action="store_true", help="small scene, 24 views, 0.2 s per call, 3 queries")
    ap.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    args = ap.parse_args(argv)
    if args.quick:
        args.preset, args.views, args.queries, args.latency = "small", args.views or 24, 3, 0.2
        args.sam_latency = min(args.sam_latency, 0.01)
    return args


def build_scene(args: argparse.Namespace, dev: torch.device) -> BigScene:
    """The preset's room (resampled to ``--gaussians`` when given), ground-truth ids attached."""
    from realm.sim import SynthConfig

    cfg = SynthConfig.preset(args.preset, seed=args.seed)
    return build_big_scene(
        args.gaussians,
        num_train=args.views or cfg.num_train_views,
        num_test=1,
        width=cfg.width,
        height=cfg.height,
        preset=args.preset,
        seed=args.seed,
        device=dev,
    )


class ServerProcess:
    """benchmarks/latency_server.py in a child process; :attr:`url` once it listens."""

    def __init__(self, args: argparse.Namespace, gt_dir: Path):
        cmd = [
            sys.executable,
            str(_HERE / "latency_server.py"),
            str(gt_dir),
            *("--port", "0", "--model", MODEL, "--latency", str(args.latency)),
            *("--concurrency", str(args.concurrency), "--jitter", str(args.jitter)),
            *("--tail-rate", str(args.tail_rate), "--tail-factor", str(args.tail_factor)),
            *("--p", str(args.p), "--seed", str(args.seed)),
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=120)
        if not line or not line[0].startswith("http"):
            self.close()
            raise SystemExit(f"bench_latency: the latency server did not start ({line[:1]})")
        self.url = line[0].strip()

    def stats(self) -> dict[str, Any]:
        import httpx

        return httpx.get(self.url.removesuffix("/v1") + "/sim/stats", timeout=10).json()

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _queries(big: BigScene, n: int) -> list[tuple[str, int]]:
    out = []
    for inst in big.instances:
        p = big.prompts.get(inst.name)
        if inst.kind == "object" and p and p.get("explicit"):
            out.append((p["explicit"][0], int(inst.id)))
    return [out[i % len(out)] for i in range(n)]


def run(args: argparse.Namespace) -> dict[str, Any]:
    from bench_query import gt_field
    from realm.agent import GroundTruthOracle, QueryConfig, QueryEngine
    from realm.models import OpenAIGrounder
    from realm.sim import make_simulated_segmenter
    from realm.sim._latency import LatencySegmenter
    from realm.sim._server import ServedSimGrounder

    dev = resolve(args.device)
    backend = render_backend(args.backend, dev)
    big = build_scene(args, dev)
    field = gt_field(big, noise=0.05, scale=10.0, seed=args.seed)
    cfg = QueryConfig(
        seed=args.seed,
        fold_verification=not args.no_fold,
        drop_decided=True,
        drop_tail_global=args.tail_global == "on",
        concurrency=args.realm_concurrency or args.concurrency,
    )
    if args.tail_quorum is not None:
        cfg = dataclasses.replace(cfg, tail_quorum=args.tail_quorum)
    if args.tail_grace is not None:
        cfg = dataclasses.replace(cfg, tail_grace=args.tail_grace)
    with tempfile.TemporaryDirectory() as tmp:
        gt_dir = Path(tmp)
        (gt_dir / "instances.json").write_text(json.dumps([i.to_json() for i in big.instances]))
        (gt_dir / "prompts.json").write_text(json.dumps(big.prompts))
        server = ServerProcess(args, gt_dir)
    try:
        inner = OpenAIGrounder(server.url, MODEL, concurrency=cfg.concurrency, image_format=args.image_format)
        inner.check()
        grounder = ServedSimGrounder(inner, server.url)
        segmenter = LatencySegmenter(make_simulated_segmenter("sim"), args.sam_latency, seed=args.seed)
        oracle = GroundTruthOracle(big.scene, big.gt_ids, backend=backend)
        engine = QueryEngine(big.scene, field, big.train, cfg=cfg, backend=backend, ground_truth=oracle)
        t0 = time.perf_counter()
        engine.prepare(closeups=args.warm == "closeups")  # once per field (QueryEngine.prepare)
        _ = engine.labels
        warm_s = time.perf_counter() - t0
        n_prepared = len(engine.views)
        rows = []
        switch = {"on": [True], "off": [False], "both": [False, True]}
        modes = [(p, t) for p in switch[args.prepare] for t in switch[args.tail]]
        runs = [(t, m) for i, t in enumerate(_queries(big, args.queries)) for m in modes[:: 1 - 2 * (i % 2)]]
        crops = _record_crops()
        for (text, target), (prepare, tail) in runs:  # 'both': off first, then on first, alternately
            crops.clear()
            _sync(dev)
            t0 = time.perf_counter()
            qcfg = dataclasses.replace(cfg, prepare_next=prepare, drop_tail=tail)
            res = engine.run(text, grounder, segmenter, cfg=qcfg)
            _sync(dev)
            wall = time.perf_counter() - t0
            s = res.accounting  # the engine's QueryAccounting summary
            tm = res.timings
            rows.append(
                {
                    "query": text,
                    "prepare": prepare,
                    "tail": tail,
                    "mllm_cancelled": s["mllm_cancelled"],
                    "tail_dropped": sum(
                        (a.grounding.error or "").startswith("dropped: slow tail")
                        for a in res.local_answers + res.verify_answers
                    ),
                    "local_views_s": tm.get("ours_local_views", 0.0),
                    "verify_views_s": tm.get("ours_verify_views", 0.0),
                    "refine_s": tm.get("ours_refine", 0.0),
                    "prep_used_s": tm.get("prep_used", 0.0),
                    "prep_discarded_s": tm.get("prep_discarded", 0.0),
                    "correct": res.target_id == target,
                    "crop_gaussians": max(crops, default=0),
                    "wall_s": wall,
                    "oracle_s": tm.get("oracle_gt", 0.0),
                    "ours_s": tm["ours_total"],
                    "mllm_s": tm["mllm_total"],
                    "sam_s": tm["sam_total"],
                    "mllm_calls": s["mllm_calls"],
                    "rounds": s["mllm_rounds"],
                    "round_s": s["mllm_round_s"],
                    "sam_calls": s["sam_calls"],
                    "prompt_tokens": s["prompt_tokens"],
                    "completion_tokens": s["completion_tokens"],
                    "image_sizes": s["image_sizes"],
                    "timings": {k: round(v, 4) for k, v in tm.items()},
                }
            )
            print(  # as it goes: a run cut short still tells its queries
                f"{len(rows)}/{len(runs)} {text!r} {_mode(prepare, tail)}: wall {wall:.2f} s, "
                f"wall - oracle {wall - rows[-1]['oracle_s']:.2f} s, ours {tm['ours_total']:.2f} s, "
                f"{s['mllm_rounds']} rounds ({' + '.join(f'{x:.2f}' for x in s['mllm_round_s'])} s), "
                f"{s['mllm_cancelled']} dropped ({rows[-1]['tail_dropped']} by the tail rule)",
                file=sys.stderr,
                flush=True,
            )
        stats = server.stats()
    finally:
        server.close()
    return {
        "device": device_name(dev),
        "render_backend": backend,
        "scene": big.source,
        "gaussians": big.scene.num_gaussians,
        "train_views": len(big.train),
        "resolution": [int(big.train.width[0]), int(big.train.height[0])],
        "server": {
            "latency_s": args.latency,
            "concurrency": args.concurrency,
            "jitter": args.jitter,
            "tail": f"{args.tail_rate:.0%} x{args.tail_factor:g}",
            "p": args.p,
            **stats,
        },
        "sam_latency_s": args.sam_latency,
        "realm_concurrency": cfg.concurrency,
        "tail_rule": {"quorum": cfg.tail_quorum, "grace": cfg.tail_grace, "global": cfg.drop_tail_global},
        "image_format": args.image_format,
        "candidate_views_s": warm_s,
        "warm": args.warm,
        "views_prepared": n_prepared,
        "queries": rows,
    }


def _record_crops() -> list[int]:
    """A list that gets the size of every crop the refinement takes (``_refine.crop_candidates``: the
    Gaussians whose centre projects into its windows), for the report."""
    from realm.agent import _refine

    sizes: list[int] = []
    inner = _refine.crop_candidates

    def recorded(*args: Any, **kwargs: Any) -> torch.Tensor:
        out = inner(*args, **kwargs)
        sizes.append(len(out))
        return out

    _refine.crop_candidates = recorded  # type: ignore[assignment]
    return sizes


def _mode(prepare: bool, tail: bool) -> str:
    return f"prepare {'on' if prepare else 'off'}, tail rule {'on' if tail else 'off'}"


def _local_round_s(q: dict[str, Any]) -> float:
    """The span of the query's last MLLM round (the local one, when the query got that far)."""
    return q["round_s"][-1] if q["round_s"] else 0.0


def print_report(r: dict[str, Any]) -> None:
    srv = r["server"]
    print(
        f"device: {r['device']} (render backend {r['render_backend']}); scene: {r['scene']}, "
        f"{r['train_views']} views at {r['resolution'][0]}x{r['resolution'][1]}\n"
        f"MLLM: simulated grounder (evaluation tool, p={srv['p']:g}) behind the latency server: "
        f"{srv['latency_s']:g} s per call, {srv['concurrency']} slots, jitter {srv['jitter']:g}, slow tail "
        f"{srv['tail']}; realm keeps {r['realm_concurrency']} requests in flight, views sent as "
        f"{r['image_format']}; SAM: simulated, {r['sam_latency_s'] * 1000:g} ms per call. Views rendered "
        f"and cached before the first query (QueryEngine.prepare, {r.get('warm', 'candidates')}: "
        f"{r.get('views_prepared', '?')} views): {r['candidate_views_s']:.2f} s. Slow-tail rule "
        f"(QueryConfig.drop_tail) {'/'.join(sorted({'on' if q['tail'] else 'off' for q in r['queries']}))}: "
        f"quorum {r['tail_rule']['quorum']:g}, grace {r['tail_rule']['grace']:g}x the median latency, "
        f"{'every round' if r['tail_rule'].get('global', False) else 'local and verification rounds'}."
    )
    rows = []
    for q in r["queries"]:
        rows.append(
            (
                q["query"],
                "on" if q["prepare"] else "off",
                "on" if q["tail"] else "off",
                "yes" if q["correct"] else "no",
                f"{q['wall_s']:.2f}",
                f"{q['wall_s'] - q['oracle_s']:.2f}",
                f"{q['ours_s']:.2f}",
                f"{q['local_views_s'] + q['verify_views_s']:.2f}",
                f"{q['prep_used_s']:.2f} / {q['prep_discarded_s']:.2f}",
                f"{q['mllm_s']:.2f}",
                str(q["mllm_calls"]),
                str(q["rounds"]),
                " + ".join(f"{t:.2f}" for t in q["round_s"]),
                f"{_local_round_s(q):.2f}",
                f"{q['mllm_cancelled']} ({q['tail_dropped']})",
                str(q["sam_calls"]),
                str(q["prompt_tokens"]),
                "/".join(q["image_sizes"]),
            )
        )
    meds = {}
    for mode in sorted({(q["prepare"], q["tail"]) for q in r["queries"]}):
        qs = [q for q in r["queries"] if (q["prepare"], q["tail"]) == mode]
        med = {k: statistics.median(q[k] for q in qs) for k in ("wall_s", "ours_s", "mllm_calls", "rounds")}
        med["wall_excl"] = statistics.median(q["wall_s"] - q["oracle_s"] for q in qs)
        med["views"] = statistics.median(q["local_views_s"] + q["verify_views_s"] for q in qs)
        med["local_round"] = statistics.median(_local_round_s(q) for q in qs)
        meds[mode] = med
        rows.append(
            (
                "**median**",
                "on" if mode[0] else "off",
                "on" if mode[1] else "off",
                f"{sum(q['correct'] for q in qs)}/{len(qs)}",
                f"**{med['wall_s']:.2f}**",
                f"**{med['wall_excl']:.2f}**",
                f"{med['ours_s']:.2f}",
                f"{med['views']:.2f}",
                "",
                "",
                f"{med['mllm_calls']:g}",
                f"**{med['rounds']:g}**",
                "",
                f"**{med['local_round']:.2f}**",
                "",
                "",
                "",
                "",
            )
        )
    header = (
        "query",
        "prepare",
        "tail rule",
        "target",
        "wall s",
        "wall - oracle s",
        "ours s",
        "local+verify views s",
        "prepared used / discarded s",
        "MLLM s",
        "MLLM calls",
        "rounds",
        "round s",
        "local round s",
        "MLLM dropped (tail rule)",
        "SAM calls",
        "prompt tokens",
        "sent sizes",
    )
    print_table(
        "Per query (wall: end to end; oracle: ground-truth renders for the simulated models; ours: realm's "
        "own time on the critical path; local+verify views: their renders on it; prepared: renders done "
        "in the preparation thread while a round was in flight, taken / discarded)",
        rows,
        header,
    )
    for mode, med in meds.items():
        bound = (med["rounds"] * srv["latency_s"] + med["ours_s"]) * 1.1
        print(
            f"\n{_mode(*mode)}: bound (median rounds x {srv['latency_s']:g} s + median ours) x 1.1 = "
            f"{bound:.2f} s; median wall - oracle = {med['wall_excl']:.2f} s "
            f"({'within' if med['wall_excl'] <= bound else 'over'} the bound); median local round "
            f"{med['local_round']:.2f} s."
        )
    print(
        f"Server: {srv['requests']} requests, at most {srv['max_in_service']} in service and "
        f"{srv['max_waiting']} waiting at once."
    )
    print_stage_profile(r["queries"])
    crops = [q["crop_gaussians"] for q in r["queries"] if q.get("crop_gaussians")]
    if crops:
        m = statistics.median(crops)
        print(
            f"\nRefinement crop (Gaussians whose centre projects into its windows): median {m:,.0f} of the "
            f"scene's {r['gaussians']:,} ({m / r['gaussians']:.1%}), {len(crops)} of {len(r['queries'])} "
            "queries reached the refinement (whose field may be sure of every Gaussian there: then nothing is optimised)."
        )


STAGE_LABELS = {
    "ours_global_views": "global views (cached candidates, selection)",
    "ours_vote": "vote and id intersection of the global replies",
    "ours_verify_views": "verification close-ups' renders",
    "ours_verify_vote": "verification votes",
    "ours_coarse": "coarse mask",
    "ours_local_views": "local views' renders (critical path)",
    "ours_local_filter": "local filter and id intersection",
    "ours_refine": "refinement (set-up + steps)",
    "refine_steps_only": "  of it: the optimisation steps",
}
"""Realm's own stages in a query's timings, in pipeline order (``refine_steps_only`` is inside
``ours_refine``)."""


def stage_profile(queries: list[dict[str, Any]]) -> list[tuple[str, float, float]]:
    """(stage, median seconds, median share of ``ours_total``) per stage of realm's own time, then the
    rest of ``ours_total`` that no stage timer holds (hooks, result assembly, thread hand-offs)."""
    out = []
    named = [k for k in STAGE_LABELS if k != "refine_steps_only"]
    for key in STAGE_LABELS:
        secs = [q["timings"].get(key, 0.0) for q in queries]
        share = [q["timings"].get(key, 0.0) / max(q["ours_s"], 1e-9) for q in queries]
        out.append((key, statistics.median(secs), statistics.median(share)))
    rest = [q["ours_s"] - sum(q["timings"].get(k, 0.0) for k in named) for q in queries]
    out.append(
        (
            "other",
            statistics.median(rest),
            statistics.median(r / max(q["ours_s"], 1e-9) for r, q in zip(rest, queries, strict=True)),
        )
    )
    out.append(("ours_total", statistics.median(q["ours_s"] for q in queries), 1.0))
    return out


def print_stage_profile(queries: list[dict[str, Any]]) -> None:
    """Median seconds per stage of realm's own time over the queries (the preparation thread's renders
    are listed apart: they are not on the critical path)."""
    rows = [
        (f"{STAGE_LABELS.get(k, k)} (`{k}`)" if k in STAGE_LABELS else k, f"{s:.3f}", f"{share:.0%}")
        for k, s, share in stage_profile(queries)
    ]
    for key in ("prep_used", "prep_discarded", "oracle_gt"):
        rows.append(
            (
                f"not in ours_total: `{key}`",
                f"{statistics.median(q['timings'].get(key, 0.0) for q in queries):.3f}",
                "",
            )
        )
    print_table(
        f"Realm's own time per stage, median of {len(queries)} queries (a stage's median share of each "
        "query's ours_total)",
        rows,
        ("stage", "median s", "share"),
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    r = run(args)
    print_report(r)
    if args.json is not None:
        write_json(args.json, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
