"""Running every query of a dataset through the agent and scoring it (``realm eval``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from realm._util import output_set, write_bytes_atomic, write_json_atomic
from realm.eval._datasets import SegDataset
from realm.eval._metrics import EvalTable, MetricConfig, ViewScore, aggregate, score_view
from realm.eval._sets import SetQueryTable, SetScoreConfig, aggregate_set_queries

if TYPE_CHECKING:
    from realm.agent import Agent, QueryConfig, SetConfig


@dataclass
class QueryRecord:
    """One query's outcome."""

    object: str
    query: str
    kind: str
    found: bool
    target_id: int | None
    miou: float
    mbiou: float
    coarse_miou: float
    coarse_mbiou: float
    timings: dict[str, float]
    mllm_calls: int = 0
    """MLLM calls the query made (its result's ``accounting``)."""
    mllm_rounds: int = 0
    """Sequential MLLM rounds the query waited for."""
    sam_calls: int = 0
    """SAM calls the query made."""
    route: str = "mllm"
    """Which path answered ("mllm" or "concept", the result's ``route``)."""


@dataclass
class EvalRun:
    table: EvalTable
    """Refined masks, per object and overall (the LERF-Mask protocol)."""
    coarse_table: EvalTable
    """The same for the coarse (classifier-only) masks, to show what the local stage adds."""
    queries: list[QueryRecord] = field(default_factory=list)

    def timing_means(self) -> dict[str, float]:
        keys = sorted({k for q in self.queries for k in q.timings})
        return {k: float(np.mean([q.timings.get(k, 0.0) for q in self.queries])) for k in keys}

    def to_dict(self) -> dict[str, Any]:
        return {
            "miou": self.table.miou,
            "mbiou": self.table.mbiou,
            "coarse_miou": self.coarse_table.miou,
            "coarse_mbiou": self.coarse_table.mbiou,
            "objects": self.table.to_dict()["objects"],
            "queries": [q.__dict__ for q in self.queries],
            "timing_means_s": self.timing_means(),
        }

    def to_markdown(self, title: str = "realm eval") -> str:
        lines = [self.table.to_markdown(title=title), ""]
        lines.append(
            f"Coarse (no local refinement): mIoU {100 * self.coarse_table.miou:.2f}, mBIoU {100 * self.coarse_table.mbiou:.2f}"
        )
        lines += [
            "",
            "| object | kind | query | found | id | IoU | BIoU | MLLM calls | rounds |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for q in self.queries:
            lines.append(
                f"| {q.object} | {q.kind} | {q.query} | {'yes' if q.found else 'no'} | {q.target_id} | "
                f"{100 * q.miou:.1f} | {100 * q.mbiou:.1f} | {q.mllm_calls} | {q.mllm_rounds} |"
            )
        if self.queries:
            lines += [
                "",
                f"Per query: {np.mean([q.mllm_calls for q in self.queries]):.1f} MLLM calls and "
                f"{np.mean([q.mllm_rounds for q in self.queries]):.2f} sequential rounds on average "
                f"(median {np.median([q.mllm_rounds for q in self.queries]):g} rounds).",
            ]
        tm = self.timing_means()
        if tm:
            lines += ["", "Mean seconds per query:", ""]
            lines += ["| stage | s |", "|---|---|"] + [f"| {k} | {v:.3f} |" for k, v in tm.items()]
        return "\n".join(lines) + "\n"


@torch.no_grad()
def render_mask(engine, mask3d: np.ndarray, cameras) -> list[np.ndarray]:
    """Render a per-Gaussian mask on cameras (one call per distinct size): (H, W) bool per view."""
    from realm.render import render

    out: list[np.ndarray | None] = [None] * len(cameras)
    m = torch.as_tensor(mask3d, dtype=torch.float32, device=engine.scene.device)[:, None]
    sizes: dict[tuple[int, int], list[int]] = {}
    for i in range(len(cameras)):
        sizes.setdefault((int(cameras.width[i]), int(cameras.height[i])), []).append(i)
    for idx in sizes.values():
        r = render(engine.scene, cameras[idx], features=m, rgb=False, depth="none", backend=engine.backend)
        assert r.features is not None
        f = r.features[..., 0].cpu().numpy() > 0.5
        for j, i in enumerate(idx):
            out[i] = f[j]
    return out  # type: ignore[return-value]


def _test_truth(dataset: SegDataset) -> tuple[dict[tuple[str, str], np.ndarray], Any]:
    """The test views' ground-truth masks ``{(view, object): mask}`` and the test cameras at each
    view's ground-truth resolution (None when there is no test view)."""
    from realm.scene import Cameras

    cams = dataset.load_cameras()
    test_idx = dataset.view_indices(dataset.test_views)
    gts: dict[tuple[str, str], np.ndarray] = {}
    for v in dataset.test_views:
        for o in dataset.objects_in(v):
            gts[(v, o)] = dataset.gt_mask(v, o)
    sized = []
    for v, i in zip(dataset.test_views, test_idx, strict=True):
        objs = dataset.objects_in(v)
        h, w = gts[(v, objs[0])].shape if objs else (int(cams.height[i]), int(cams.width[i]))
        sized.append(cams[[i]].resized_to(w, h))
    return gts, (Cameras.concat(sized) if sized else None)


def evaluate(
    agent: Agent,
    dataset: SegDataset,
    *,
    kinds: tuple[str, ...] = ("explicit", "implicit"),
    metric: MetricConfig = MetricConfig(),
    on_query: Callable[[int, int, str], None] | None = None,
    cfg: QueryConfig | None = None,
) -> EvalRun:
    """Run every query of ``dataset`` (of the given kinds) with ``agent`` (``cfg``: the queries'
    configuration, default the agent's) and score the rendered 3D masks on the test views where its
    object is annotated."""
    engine = agent.engine
    gts, test_cams = _test_truth(dataset)
    pairs = [(o, q) for o, q in dataset.queries() if q.kind in kinds]
    records: list[ViewScore] = []
    coarse_records: list[ViewScore] = []
    qrecs: list[QueryRecord] = []
    for k, (obj, q) in enumerate(pairs):
        if on_query:
            on_query(k, len(pairs), q.text)
        r = agent.query(q.text, cfg=cfg)
        views = [v for v in dataset.test_views if (v, obj) in gts]
        pos = [dataset.test_views.index(v) for v in views]
        mine, mine_c = [], []
        if views and test_cams is not None:
            sub = test_cams[pos]
            preds = render_mask(engine, r.mask3d, sub)
            predc = render_mask(engine, r.coarse_mask3d, sub)
            for v, p, pc in zip(views, preds, predc, strict=True):
                mine.append(score_view(p, gts[(v, obj)], obj=obj, view=v, config=metric))
                mine_c.append(score_view(pc, gts[(v, obj)], obj=obj, view=v, config=metric))
        records += mine
        coarse_records += mine_c
        qrecs.append(
            QueryRecord(
                object=obj,
                query=q.text,
                kind=q.kind,
                found=r.found,
                target_id=r.target_id,
                miou=float(np.mean([s.iou for s in mine])) if mine else float("nan"),
                mbiou=float(np.mean([s.biou for s in mine])) if mine else float("nan"),
                coarse_miou=float(np.mean([s.iou for s in mine_c])) if mine_c else float("nan"),
                coarse_mbiou=float(np.mean([s.biou for s in mine_c])) if mine_c else float("nan"),
                timings=dict(r.timings),
                mllm_calls=int(r.accounting.get("mllm_calls", 0)),
                mllm_rounds=int(r.accounting.get("mllm_rounds", 0)),
                sam_calls=int(r.accounting.get("sam_calls", 0)),
                route=str(getattr(r, "route", "mllm")),
            )
        )
    return EvalRun(aggregate(records), aggregate(coarse_records), qrecs)


def write_eval(
    run: EvalRun,
    out: str | Path,
    *,
    title: str = "realm eval",
    extra: dict | None = None,
    sets: SetEvalRun | None = None,
) -> None:
    """Write ``eval.json`` and ``eval.md`` as one output set ``out`` (:func:`realm._util.output_set`);
    ``sets``: the set queries' scores, under ``"set_queries"`` and in a section of ``eval.md``."""
    d = run.to_dict()
    if extra:
        d.update(extra)
    md = run.to_markdown(title)
    if sets is not None:
        d["set_queries"] = sets.to_dict()
        md += "\n" + sets.to_markdown()
    with output_set(out, command="realm eval", replaces=("eval.json", "eval.md")) as tmp:
        write_json_atomic(tmp / "eval.json", d)
        write_bytes_atomic(tmp / "eval.md", md.encode())


# ------------------------------------------------------------------------------------------ set queries


@dataclass
class SetEvalRun:
    """Set queries (``queries.json``: several objects, look-alike pairs, absent objects) run with
    ``targets="many"`` and scored by :mod:`realm.eval._sets`."""

    table: SetQueryTable
    records: list[dict[str, Any]] = field(default_factory=list)
    """Per query: text, type, targets (names), said not found, predicted field ids, scores, timings."""

    def to_dict(self) -> dict[str, Any]:
        d = self.table.to_dict()
        d.pop("queries")
        return {**d, "queries": self.records}

    def to_markdown(self) -> str:
        lines = ["## Set queries (several objects, absent objects)", "", self.table.to_markdown()]
        lines += [
            "| type | query | targets | found | ids | union IoU | precision | recall |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in self.records:
            lines.append(
                f"| {r['type']} | {r['query']} | {', '.join(r['targets']) or '-'} | "
                f"{'no' if r['said_absent'] else 'yes'} | {r['ids']} | {100 * r['union_iou']:.1f} | "
                f"{100 * r['precision']:.0f} | {100 * r['recall']:.0f} |"
            )
        return "\n".join(lines) + "\n"


def evaluate_set_queries(
    agent: Agent,
    dataset: SegDataset,
    queries: list[dict[str, Any]],
    *,
    cfg: QueryConfig | None = None,
    sets: SetConfig | None = None,
    config: SetScoreConfig = SetScoreConfig(),
    on_query: Callable[[int, int, str], None] | None = None,
) -> SetEvalRun:
    """Run every set query (``{text, type, targets: [object names]}``, e.g. ``GroundTruth.set_queries``)
    with ``agent.query(text, targets="many")`` and score each target's rendered 3D mask on the test
    views against the union of the named objects' masks (:func:`realm.eval.score_set_query`)."""
    from realm.eval._sets import score_set_query

    gts, test_cams = _test_truth(dataset)
    views = list(dataset.test_views)
    scores, records = [], []
    for k, rec in enumerate(queries):
        text, names = str(rec["text"]), [str(t) for t in rec.get("targets", [])]
        if on_query:
            on_query(k, len(queries), text)
        r = agent.query(text, cfg=cfg, targets="many", sets=sets)
        targets = getattr(r, "targets", [])
        masks = [t.mask3d for t in targets] or ([r.mask3d] if r.found else [])
        preds = []
        for m in masks:
            rendered = render_mask(agent.engine, m, test_cams) if test_cams is not None else []
            preds.append(dict(zip(views, rendered, strict=True)))
        truth = {n: {v: gts[(v, n)] for v in views if (v, n) in gts} for n in names}
        s = score_set_query(preds, truth, query=text, said_absent=not r.found, config=config)
        scores.append(s)
        records.append(
            {
                "query": text,
                "type": rec.get("type", ""),
                "targets": names,
                "said_absent": s.said_absent,
                "ids": [t.id for t in targets] if targets else ([r.target_id] if r.found else []),
                "union_iou": s.union_iou,
                "union_biou": s.union_biou,
                "per_target_iou": {t.object: t.iou for t in s.per_target},
                "precision": s.precision,
                "recall": s.recall,
                "message": r.message,
                "timings": dict(r.timings),
            }
        )
    return SetEvalRun(aggregate_set_queries(scores), records)
