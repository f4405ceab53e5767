"""Scoring of a dataset run (``realm eval DATASET``): each scene's status and summary, the means over
the scenes, and the dataset table (the paper's Table-1 layout)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class SceneStatus:
    """One scene of a dataset run."""

    name: str
    path: str
    status: str
    """'done' (computed now), 'reused' (a saved result with the same fingerprint) or 'failed'."""
    error: str | None = None
    """The failed task's one-line error."""
    summary: dict[str, Any] = field(default_factory=dict)
    """The numbers the dataset table shows (mIoU, mBIoU, ... for eval; ids, IoU for fields)."""
    wall_s: float = 0.0


@dataclass
class DatasetRun:
    """Every scene of a dataset run, in dataset order."""

    scenes: list[SceneStatus]
    executor: str
    overall: dict[str, float] = field(default_factory=dict)
    """Means over the scenes that have a result (each scene weighs the same)."""

    @property
    def failed(self) -> list[SceneStatus]:
        return [s for s in self.scenes if s.status == "failed"]

    def to_dict(self) -> dict[str, Any]:
        return {
            "executor": self.executor,
            "overall": self.overall,
            "scenes": [asdict(s) for s in self.scenes],
        }


def mean_of(xs: Sequence[float | None]) -> float:
    vals = [x for x in xs if x is not None and not math.isnan(x)]
    return float(sum(vals) / len(vals)) if vals else float("nan")


SET_KEYS = {
    "set_miou": "miou",
    "set_mbiou": "mbiou",
    "set_target_miou": "target_miou",
    "set_precision": "precision",
    "set_recall": "recall",
    "set_false_absent_rate": "false_absent_rate",
    "set_absent_accuracy": "absent_accuracy",
}
"""Summary key of a scene's set-query figure -> its key in ``eval.json``'s ``set_queries``
(:class:`realm.eval.SetQueryTable`); the dataset means average them over the scenes that have them."""


def eval_summary(d: dict[str, Any]) -> dict[str, Any]:
    out = {
        "miou": d["miou"],
        "mbiou": d["mbiou"],
        "coarse_miou": d["coarse_miou"],
        "coarse_mbiou": d["coarse_mbiou"],
        "n_queries": len(d["queries"]),
        "n_objects": len(d["objects"]),
    }
    sq = d.get("set_queries")
    if sq is not None:
        out.update({k: sq[v] for k, v in SET_KEYS.items()})
        out["n_set_present"], out["n_set_absent"] = sq["n_present"], sq["n_absent"]
    return out


def dataset_means(summaries: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Means over the scenes' ``summaries`` (each scene weighs the same) of mIoU / mBIoU (coarse too)
    and of the set-query figures that some scene has."""
    keys = ["miou", "mbiou", "coarse_miou", "coarse_mbiou"]
    keys += [k for k in SET_KEYS if any(k in h for h in summaries)]
    return {k: mean_of([h.get(k) for h in summaries]) for k in keys}


def _pct(v: float | None) -> str:
    return "-" if v is None or math.isnan(v) else f"{100 * v:.1f}"


def dataset_markdown(run: DatasetRun, *, title: str = "realm eval") -> str:
    """The dataset table: the paper's Table-1 layout (mIoU / mBIoU per scene, then their mean), a row
    per scene, and the failed scenes with their errors."""
    ok = [s for s in run.scenes if s.status != "failed"]
    head = (
        "| method | "
        + " | ".join(f"{s.name} mIoU | {s.name} mBIoU" for s in ok)
        + " | mean mIoU | mean mBIoU |"
    )
    cells = " | ".join(f"{_pct(s.summary['miou'])} | {_pct(s.summary['mbiou'])}" for s in ok)
    lines = [
        f"# {title}",
        "",
        f"{len(ok)} of {len(run.scenes)} scenes; executor: {run.executor}",
        "",
        head,
        "|" + " --- |" * (2 * len(ok) + 3),
        f"| realm | {cells} | **{_pct(run.overall.get('miou'))}** | **{_pct(run.overall.get('mbiou'))}** |",
        "",
        "| scene | status | queries | mIoU | mBIoU | coarse mIoU | coarse mBIoU |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for s in run.scenes:
        m = s.summary
        if s.status == "failed":
            lines.append(f"| {s.name} | failed: {s.error} | | | | | |")
        else:
            lines.append(
                f"| {s.name} | {s.status} | {m['n_queries']} | {_pct(m['miou'])} | {_pct(m['mbiou'])} | "
                f"{_pct(m['coarse_miou'])} | {_pct(m['coarse_mbiou'])} |"
            )
    o = run.overall
    lines.append(
        f"| **mean** | | | **{_pct(o.get('miou'))}** | **{_pct(o.get('mbiou'))}** | "
        f"{_pct(o.get('coarse_miou'))} | {_pct(o.get('coarse_mbiou'))} |"
    )
    if any("set_miou" in s.summary for s in ok):
        lines += ["", *_set_table(run)]
    return "\n".join(lines) + "\n"


def _set_table(run: DatasetRun) -> list[str]:
    """The set queries' rows of the dataset table (scenes run with ``EvalSpec.set_queries``)."""
    cols = ("set_miou", "set_target_miou", "set_precision", "set_recall", "set_false_absent_rate")
    lines = [
        "Set queries (several objects; absent objects):",
        "",
        "| scene | queries | mIoU (union) | per-target mIoU | precision | recall | said not found | "
        "absent queries | absent said not found |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for s in run.scenes:
        m = s.summary
        if s.status == "failed" or "set_miou" not in m:
            continue
        cells = " | ".join(_pct(m[k]) for k in cols)
        lines.append(
            f"| {s.name} | {m['n_set_present']} | {cells} | {m['n_set_absent']} | "
            f"{_pct(m['set_absent_accuracy'])} |"
        )
    o = run.overall
    cells = " | ".join(f"**{_pct(o.get(k))}**" if k == "set_miou" else _pct(o.get(k)) for k in cols)
    lines.append(f"| **mean** | | {cells} | | {_pct(o.get('set_absent_accuracy'))} |")
    return lines
