"""PNG plots of the accuracy benchmark (matplotlib's Agg canvas; pyplot's global state is not used)."""

from __future__ import annotations

import math
from pathlib import Path

from realm._util import atomic_path

STAGES: tuple[str, ...] = (
    "ours_global_views",
    "ours_fallback_views",
    "ours_verify_views",
    "ours_vote",
    "ours_verify_vote",
    "ours_coarse",
    "ours_local_views",
    "ours_local_filter",
    "ours_refine",
    "mllm_global",
    "mllm_fallback",
    "mllm_verify",
    "mllm_local",
    "sam_global",
    "sam_fallback",
    "sam_verify",
    "sam_local",
    "oracle_gt",
)
"""Per-query stage timings of ``QueryResult.timings`` stacked in the time plot (totals left out;
'oracle_gt' is the ground-truth rendering the simulated models need: evaluation overhead, not realm's)."""
DPI = 110
"""Resolution of the written PNGs."""


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    return path


def plot_accuracy_vs_error(
    series: dict[str, list[tuple[float, float]]],
    path: str | Path,
    *,
    per_scene: dict[str, dict[str, list[tuple[float, float]]]] | None = None,
    title: str = "mIoU vs simulated-MLLM error rate",
) -> Path:
    """Line plot of mIoU (in %) against the error rate p, one line per method (``series``: method ->
    [(p, mIoU in [0, 1])]); ``per_scene`` (method -> scene -> points) adds thin per-scene lines."""
    fig = _figure(6.4, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    styles = ["-o", "--s", ":^", "-.d"]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for k, (method, pts) in enumerate(series.items()):
        pts = sorted((p, v) for p, v in pts if not math.isnan(v))
        color = colors[k % len(colors)]
        if per_scene and method in per_scene:
            for scene_pts in per_scene[method].values():
                sp = sorted((p, v) for p, v in scene_pts if not math.isnan(v))
                ax.plot([p for p, _ in sp], [100 * v for _, v in sp], "-", color=color, alpha=0.25, lw=1)
        ax.plot(
            [p for p, _ in pts],
            [100 * v for _, v in pts],
            styles[k % len(styles)],
            color=color,
            lw=2,
            label=method,
        )
    ax.set_xlabel("simulated MLLM error rate p (share of wrong-object answers)")
    ax.set_ylabel("mIoU (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.set_title(title + "\n(SIMULATED 2D models; thin lines: single scenes)", fontsize=9)
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, Path(path))


def plot_stage_times(
    bars: dict[str, dict[str, float]], path: str | Path, *, title: str = "mean seconds per query, by stage"
) -> Path:
    """Horizontal stacked bars: per run title (``bars``: title -> stage -> mean seconds per query), the
    ``STAGES`` timings stacked (realm's own work 'ours_*', grounder 'mllm_*', segmenter 'sam_*')."""
    import matplotlib

    titles = list(bars)
    present = [s for s in STAGES if any(float(bars[t].get(s, 0.0)) > 0 for t in titles)]
    # the legend goes below the bars, four entries a row
    legend_rows = -(-len(present) // 4)
    bars_h, legend_h = 1.3 + 0.36 * max(len(titles), 1), 0.3 + 0.2 * legend_rows
    fig = _figure(10.0, bars_h + legend_h)
    grid = fig.add_gridspec(2, 1, height_ratios=[bars_h, legend_h])
    ax, lax = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])
    cmap = matplotlib.colormaps["tab20"]
    left = [0.0] * len(titles)
    ys = list(range(len(titles)))[::-1]
    for s_i, stage in enumerate(STAGES):
        if stage not in present:
            continue
        widths = [float(bars[t].get(stage, 0.0)) for t in titles]
        hatch = {"ours": "", "mllm": "//", "sam": "..", "oracle": "xx"}[stage.split("_")[0]]
        ax.barh(
            ys, widths, left=left, color=cmap(s_i % 20), hatch=hatch, edgecolor="white", lw=0.5, label=stage
        )
        left = [a + b for a, b in zip(left, widths, strict=True)]
    ax.set_yticks(ys, titles, fontsize=8)
    ax.set_xlabel("seconds per query (mean)")
    ax.set_title(title + "\n(mllm_* / sam_* are the SIMULATED models' time)", fontsize=9)
    ax.grid(True, axis="x", alpha=0.3)
    lax.axis("off")
    lax.legend(*ax.get_legend_handles_labels(), fontsize=7, loc="center", ncol=4, frameon=False)
    return _save(fig, Path(path))
