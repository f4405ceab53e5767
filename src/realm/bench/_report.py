"""The accuracy benchmark's report: OUT/report.md (tables + plots at a glance) and OUT/results.json."""

from __future__ import annotations

import math
from pathlib import Path

from realm._runs import finite
from realm._util import write_bytes_atomic, write_json_atomic
from realm.bench._config import TableRow, split_track

ACCURACY_PLOT = "accuracy_vs_error.png"
"""File name of the mIoU-vs-error-rate plot."""
TIMES_PLOT = "stage_times.png"
"""File name of the time-per-stage plot."""


def _pct(v: float) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def _s(v: float) -> str:
    return f"{v:.2f}" if v >= 0.1 else f"{v:.3f}"


def _calls_rounds(run) -> str:
    """Mean MLLM calls / sequential rounds per query of a run (over its scenes' queries)."""
    qs = [q for sc in run.scenes.values() for q in sc.queries]
    if not qs:
        return "n/a"
    calls = sum(q.get("mllm_calls", 0) for q in qs) / len(qs)
    rounds = sum(q.get("mllm_rounds", 0) for q in qs) / len(qs)
    return f"{calls:.1f} / {rounds:.2f}"


def _tracks(result) -> dict[str, list[str]]:
    """The suite's scene tasks per track ('surfel', 'trained'), in order."""
    out: dict[str, list[str]] = {}
    for s in result.scenes:
        out.setdefault(split_track(s)[1], []).append(s)
    return out


def _mean(vals) -> float:
    vals = [v for v in vals if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def track_table(result) -> list[str]:
    """With both tracks: method, p, track, mIoU / mBIoU per scene, then the track's overall (mean over its
    scenes), coarse mIoU and right-object rate: the two tracks side by side, row under row."""
    tracks = _tracks(result)
    if len(tracks) < 2:
        return []
    bases = list(dict.fromkeys(split_track(s)[0] for s in result.scenes))
    head = "| method | p | track | " + "".join(f"{b} mIoU / mBIoU | " for b in bases)
    head += "**overall mIoU** | **overall mBIoU** | coarse mIoU | right object |"
    lines = [head, "|---|---:|---|" + "---:|" * len(bases) + "---:|---:|---:|---:|"]
    rows = [*result.plan.main, *result.plan.ablations]
    seen = set()
    for row in rows:
        if row.run in seen:
            continue
        seen.add(row.run)
        r = result.runs[row.run]
        for track, names in tracks.items():
            by_base = {split_track(s)[0]: r.scenes[s] for s in names}
            cells = [
                f"{_pct(by_base[b].miou)} / {_pct(by_base[b].mbiou)}" if b in by_base else "-" for b in bases
            ]
            sr = list(by_base.values())
            lines.append(
                f"| {row.title} | {row.p:g} | {track} | "
                + "".join(c + " | " for c in cells)
                + f"**{_pct(_mean(x.miou for x in sr))}** | **{_pct(_mean(x.mbiou for x in sr))}** | "
                f"{_pct(_mean(x.coarse_miou for x in sr))} | {_pct(_mean(x.right_object_rate for x in sr))}% |"
            )
    return lines


def main_table(result) -> list[str]:
    """Markdown rows: method, p, then mIoU / mBIoU per scene (with several scenes), then overall (mean
    over scenes)."""
    scenes = list(result.scenes) if len(result.scenes) > 1 else []
    head = "| method | p | " + "".join(f"{s} mIoU / mBIoU | " for s in scenes)
    head += "**overall mIoU** | **overall mBIoU** | coarse mIoU | right object |"
    sep = "|---|---:|" + "---:|" * len(scenes) + "---:|---:|---:|---:|"
    lines = [head, sep]
    for row in result.plan.main:
        r = result.runs[row.run]
        cells = [f"{_pct(r.scenes[s].miou)} / {_pct(r.scenes[s].mbiou)}" for s in scenes]
        lines.append(
            f"| {row.title} | {row.p:g} | "
            + "".join(c + " | " for c in cells)
            + f"**{_pct(r.miou)}** | **{_pct(r.mbiou)}** | {_pct(r.coarse_miou)} | {_pct(r.right_object_rate)}% |"
        )
    return lines


def ablation_table(result) -> list[str]:
    """Markdown rows of the ablations (all at ``ablation_p``), overall numbers and time per query."""
    rows: tuple[TableRow, ...] = result.plan.ablations
    if not rows:
        return []
    scenes = list(result.scenes) if len(result.scenes) > 1 else []
    head = "| variant | " + "".join(f"{s} mIoU | " for s in scenes)
    head += "**mIoU** | **mBIoU** | coarse mIoU | right object | s / query | MLLM calls / rounds per query |"
    lines = [head, "|---|" + "---:|" * len(scenes) + "---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        r = result.runs[row.run]
        same = " (= full)" if row.method != "full" and row.run == rows[0].run else ""
        cells = [_pct(r.scenes[s].miou) for s in scenes]
        lines.append(
            f"| {row.title}{same} | "
            + "".join(c + " | " for c in cells)
            + f"**{_pct(r.miou)}** | **{_pct(r.mbiou)}** | {_pct(r.coarse_miou)} | "
            f"{_pct(r.right_object_rate)}% | {_s(r.timing_means_s.get('total', 0.0))} | "
            f"{_calls_rounds(r)} |"
        )
    return lines


def route_table(result) -> list[str]:
    """Markdown rows of the route table: at each routed error rate, the MLLM path and the routed path
    side by side (accuracy, share of queries the concept segmenter answered, model calls per query)."""
    rows: tuple[TableRow, ...] = getattr(result.plan, "routes", ())
    if not rows:
        return []
    head = (
        "| path | p | **mIoU** | **mBIoU** | right object | answered by the concept segmenter | "
        "MLLM calls / rounds per query | segmenter calls per query | s / query |"
    )
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        r = result.runs[row.run]
        qs = [q for sc in r.scenes.values() for q in sc.queries]
        concept = sum(q.get("route") == "concept" for q in qs) / max(1, len(qs))
        seg = sum(q.get("sam_calls", 0) for q in qs) / max(1, len(qs))
        lines.append(
            f"| {row.title} | {row.p:g} | **{_pct(r.miou)}** | **{_pct(r.mbiou)}** | "
            f"{_pct(r.right_object_rate)}% | {_pct(concept)}% | {_calls_rounds(r)} | {seg:.1f} | "
            f"{_s(r.timing_means_s.get('total', 0.0))} |"
        )
    return lines


def _plots(result, out: Path) -> dict[str, str]:
    from realm.bench._plots import plot_accuracy_vs_error, plot_stage_times

    series: dict[str, list[tuple[float, float]]] = {}
    per_scene: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for row in result.plan.main:
        r = result.runs[row.run]
        series.setdefault(row.title, []).append((row.p, r.miou))
        for s, sr in r.scenes.items():
            per_scene.setdefault(row.title, {}).setdefault(s, []).append((row.p, sr.miou))
    for row in result.plan.main:
        if row.method == "full":
            series.setdefault("REALM coarse (no refinement)", []).append(
                (row.p, result.runs[row.run].coarse_miou)
            )
    written = {"accuracy": ACCURACY_PLOT}
    plot_accuracy_vs_error(
        series, out / ACCURACY_PLOT, per_scene=per_scene if len(result.scenes) > 1 else None
    )

    bars: dict[str, dict[str, float]] = {}
    shown: set[str] = set()
    for row in (*result.plan.main, *result.plan.ablations):
        if row.run not in shown:  # a run two rows share (n_cluster = 24 is the full method) once
            shown.add(row.run)
            bars[f"{row.title}, p={row.p:g}"] = result.runs[row.run].timing_means_s
    plot_stage_times(bars, out / TIMES_PLOT)
    written["times"] = TIMES_PLOT
    return written


def _query_line(cfg) -> str:
    import dataclasses

    from realm.agent import QueryConfig

    paper = QueryConfig()
    diff = [
        f"{f.name}={getattr(cfg.query, f.name)} (paper {getattr(paper, f.name)})"
        for f in dataclasses.fields(QueryConfig)
        if getattr(cfg.query, f.name) != getattr(paper, f.name)
    ]
    return (
        f"Full method: QueryConfig {'as in the paper' if not diff else 'with ' + ', '.join(diff)}; identity "
        f"field: simulated masks seed {cfg.seed} lifted at <= {cfg.field_max_side} px."
    )


def render_markdown(result, plots: dict[str, str]) -> str:
    from realm.bench._accuracy import SIMULATED_NOTE

    cfg = result.config
    env = result.environment
    lines = [
        "# realm bench accuracy",
        "",
        f"> **Simulated 2D models.** {SIMULATED_NOTE}",
        "",
        f"Scenes: {', '.join(result.scenes)} (preset `{cfg.preset}`, seed {cfg.seed}); error rates p = "
        f"{', '.join(f'{p:g}' for p in cfg.error_rates)}; ablations at p = {cfg.ablation_p:g}; queries: "
        f"{' + '.join(cfg.kinds)}"
        + (f" (at most {cfg.queries_per_kind} per object and kind)" if cfg.queries_per_kind else " (all)")
        + ". Metrics: LERF-Mask protocol (Gaussian Grouping's mIoU / boundary mIoU on the held-out test "
        "views); overall = mean over scenes; 'coarse' = the identity field's mask without local refinement; "
        "'right object' = the chosen id is mostly the queried ground-truth object.",
        "",
        _query_line(cfg),
        "",
        "## Main table (mIoU / mBIoU in %)",
        "",
        *main_table(result),
        "",
    ]
    tt = track_table(result)
    if tt:
        lines += [
            "## Surfel and trained tracks side by side (mIoU / mBIoU in %; overall = mean over the "
            "track's scenes)",
            "",
            *tt,
            "",
        ]
    if "accuracy" in plots:
        lines += [f"![mIoU vs error rate]({plots['accuracy']})", ""]
    ab = ablation_table(result)
    if ab:
        lines += [
            f"## Ablations at p = {cfg.ablation_p:g} (the paper's Table 4; % and mean seconds per query)",
            "",
        ]
        lines += [*ab, ""]
    rt = route_table(result)
    if rt:
        lines += [
            "## Query routes side by side (% and per query; the routed path sends explicit noun phrases to "
            "the SIMULATED concept segmenter, with no MLLM call, and the rest to the simulated MLLM)",
            "",
            *rt,
            "",
        ]
    if "times" in plots:
        lines += [
            "## Time per stage",
            "",
            "Mean seconds per query; `ours_*` is realm's own work, `mllm_*` / `sam_*` the simulated grounder / "
            "segmenter, `oracle_gt` the ground-truth renders the simulated models need (evaluation overhead, "
            "not part of realm's time).",
            "",
            f"![time per stage]({plots['times']})",
            "",
        ]
    lines += [
        "## Scenes",
        "",
        "| scene | difficulty | objects | Gaussians | train / test views | size | field held-out IoU | "
        "label purity | objects without a field id | reused |",
        "|---|---|---:|---:|---:|---|---:|---:|---|---|",
    ]
    for s in result.scenes.values():
        q = s.field_quality or {}
        reused = ", ".join(x for x, y in (("scene", s.reused_scene), ("field", s.reused_field)) if y) or "no"
        lines.append(
            f"| {s.name} | {s.description} | {s.num_objects} | {s.num_gaussians} | {s.num_train_views} / "
            f"{s.num_test_views} | {s.width}x{s.height} | {q.get('best_match_iou_mean', float('nan')):.3f} | "
            f"{q.get('label_purity', float('nan')):.3f} | {', '.join(s.objects_without_field_id) or 'none'} | "
            f"{reused} |"
        )
    unscored = {s.name: s.unscored_objects for s in result.scenes.values() if s.unscored_objects}
    if unscored:
        lines += [
            "",
            "Objects seen in no test view (no ground truth, not queried): "
            + "; ".join(f"{k}: {', '.join(v)}" for k, v in unscored.items()),
        ]
    t = result.timings_s
    lines += [
        "",
        "## Machine",
        "",
        f"- device: `{env['device']}`" + (f" ({env['gpu']}, CUDA {env['cuda']})" if env.get("gpu") else ""),
        f"- CPU: {env['cpu']} ({env['cpu_count']} cores, torch threads {env['torch_threads']})",
        f"- torch {env['torch']}, Python {env['python']}, realm {env['realm']}"
        + (f" (git {env['git_commit']})" if env.get("git_commit") else ""),
        f"- platform: {env['platform']}; render backend: `{env['render_backend']}`",
        f"- runtime: total {t.get('total', 0):.0f} s (scenes + fields {t.get('scenes', 0):.0f} s, "
        f"queries {t.get('queries', 0):.0f} s"
        + (
            f", summed over {len(result.scenes)} scene tasks that ran on "
            f"{getattr(result, 'executor', 'workers')} for {t['workers']:.0f} s"
            if "workers" in t
            else ""
        )
        + f"); {len(result.runs)} distinct runs"
        + (
            f"; {len(getattr(result, 'reused_runs', []))} of {len(result.runs) * len(result.scenes)} scene runs reused from "
            "`runs/` (their times are from the call that made them)"
            if getattr(result, "reused_runs", None)
            else ""
        ),
        "",
        "Every number, per object and per query, is in `results.json`.",
        "",
    ]
    return "\n".join(lines)


def write_report(result, out: str | Path) -> Path:
    """Write ``out/results.json``, the plots and ``out/report.md``; returns the report's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots = _plots(result, out)
    d = result.to_json()
    d["plots"] = plots
    write_json_atomic(out / "results.json", finite(d))
    write_bytes_atomic(out / "report.md", render_markdown(result, plots).encode())
    return out / "report.md"
