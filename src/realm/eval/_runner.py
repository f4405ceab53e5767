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

if TYPE_CHECKING:
    from realm.agent import Agent, QueryConfig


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
    cams = dataset.load_cameras()
    test_idx = dataset.view_indices(dataset.test_views)
    gts: dict[tuple[str, str], np.ndarray] = {}
    for v in dataset.test_views:
        for o in dataset.objects_in(v):
            gts[(v, o)] = dataset.gt_mask(v, o)
    # test cameras at the ground-truth resolution of each view
    sized = []
    for v, i in zip(dataset.test_views, test_idx, strict=True):
        objs = dataset.objects_in(v)
        h, w = gts[(v, objs[0])].shape if objs else (int(cams.height[i]), int(cams.width[i]))
        sized.append(cams[[i]].resized_to(w, h))
    from realm.scene import Cameras

    test_cams = Cameras.concat(sized) if sized else None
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
            )
        )
    return EvalRun(aggregate(records), aggregate(coarse_records), qrecs)


def write_eval(
    run: EvalRun, out: str | Path, *, title: str = "realm eval", extra: dict | None = None
) -> None:
    """Write ``eval.json`` and ``eval.md`` as one output set ``out`` (:func:`realm._util.output_set`)."""
    d = run.to_dict()
    if extra:
        d.update(extra)
    with output_set(out, command="realm eval", replaces=("eval.json", "eval.md")) as tmp:
        write_json_atomic(tmp / "eval.json", d)
        write_bytes_atomic(tmp / "eval.md", run.to_markdown(title).encode())
