"""Set queries on the query engine: multi-target LMSeg per view, the set vote (:mod:`realm.agent._sets`),
verification, one local round for every target, refinement per target (a loop), the result."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from realm.agent._config import QueryConfig
from realm.agent._query import QueryEngine, QueryResult, QueryRun, RenderedViews, no_stage
from realm.agent._refine import RefineJob
from realm.agent._round import SetViewAnswer, Stage, ViewJob
from realm.agent._sets import SetConfig, set_vote
from realm.agent._timing import ORACLE_KEY, StageTimer
from realm.models import BoxSegmenter, Grounder
from realm.scene import Cameras


class MultiRound(Stage):
    """A round of set queries: the multi-target prompt, no early end (every view's answer counts)."""

    multi = True

    def __init__(self, jobs: list[ViewJob]):
        super().__init__(jobs)


# ------------------------------------------------------------------------------------------ the result


@dataclass(kw_only=True)
class SetTarget:
    """One target of a set query."""

    id: int
    """The identity field's id."""
    mask3d: np.ndarray
    """(N,) bool refined per-Gaussian mask."""
    coarse_mask3d: np.ndarray
    """(N,) bool mask from the classifier alone."""
    votes: int
    """Views (global, fallback and verification) whose answer named it."""
    shown: int
    """Views asked that show it."""
    label: str = ""
    """The label the grounder gave it most often."""
    explanation: str = ""
    """The grounder's rationale of its first box naming it."""
    local_views: list[str] = field(default_factory=list)
    """Local views whose masks refined it."""
    message: str = ""
    """A note on a fallback taken (e.g. no local view sees it)."""

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "votes": self.votes,
            "shown": self.shown,
            "share": round(self.votes / max(self.shown, 1), 4),
            "label": self.label,
            "explanation": self.explanation,
            "mask_gaussians": int(self.mask3d.sum()),
            "coarse_mask_gaussians": int(self.coarse_mask3d.sum()),
            "local_views": self.local_views,
            "message": self.message,
        }


@dataclass(kw_only=True)
class SetQueryResult(QueryResult):
    """A multi-target query's outcome: :class:`QueryResult` (``mask3d`` / ``coarse_mask3d`` the union of
    the targets', ``target_id`` the first target's, ``global_answers`` one entry per box or per
    box-less view) plus the targets. ``to_json`` adds ``targets_mode`` "many", ``targets``, ``absent``,
    ``explanation`` and ``shown``."""

    targets: list[SetTarget] = field(default_factory=list)
    """The objects the query names (most votes first; empty when not found)."""
    absent: bool = False
    """Whether the answer is "not found" (the evidence says no object fits)."""
    explanation: str = ""
    """The model's explanation of a not-found answer (or of the first target)."""
    shown: dict[int, int] = field(default_factory=dict)
    """Field id -> views asked (global, fallback, verification) that show it."""
    set_config: dict[str, Any] = field(default_factory=dict)
    """The :class:`SetConfig` of this query, as a dict."""

    @property
    def target_ids(self) -> list[int]:
        return [t.id for t in self.targets]

    def to_json(self) -> dict[str, Any]:
        doc = super().to_json()
        doc.update(
            answer=f"{len(self.targets)} target(s)" if self.found else "not found",
            targets_mode="many",
            absent=self.absent,
            explanation=self.explanation,
            targets=[t.to_json() for t in self.targets],
            shown={str(k): v for k, v in self.shown.items()},
            set_config=self.set_config,
        )
        return doc


# ------------------------------------------------------------------------------------------ the query


def run_set_query(
    engine: QueryEngine,
    query: str,
    grounder: Grounder,
    segmenter: BoxSegmenter,
    *,
    cfg: QueryConfig | None = None,
    sets: SetConfig = SetConfig(),
    on_stage: Callable[[str], None] | None = None,
) -> SetQueryResult:
    """Ground a query about zero, one or several objects on ``engine`` (see the module notes)."""
    q = QueryRun(
        query, cfg or engine.cfg, grounder, segmenter, on_stage or no_stage, StageTimer(engine.clock)
    )
    t_all = engine.clock()
    result = _SetRun(engine, q, sets).run()
    q.timer.finish(engine.clock() - t_all)
    return result


@dataclass
class _LocalRound:
    """The one local round of every target: its views, their answers and each target's positions."""

    views: RenderedViews | None = None
    answers: list[SetViewAnswer] = field(default_factory=list)
    mine: dict[int, list[int]] = field(default_factory=dict)
    """Target id -> positions (into ``views``) of its local views."""


class _SetRun:
    """The stages of one set query on an engine (its caches, renders, close-ups and refinement)."""

    def __init__(self, engine: QueryEngine, q: QueryRun, sets: SetConfig):
        self.e, self.q, self.sets = engine, q, sets

    def run(self) -> SetQueryResult:
        e, q, cfg, sets = self.e, self.q, self.q.cfg, self.sets
        cand, answers, views = self._global()
        with q.timer.add("ours_vote"):
            votes, scores, shown = _tally(answers, views.id_maps, cfg.min_id_pixels, sets.shown_share)
            vote = set_vote(votes, shown, sets)
        verify: list[SetViewAnswer] = []
        if vote.undecided and sets.verify_views > 0 and sets.verify_share <= 1.0:
            q.stage("verification close-ups (MLLM)")
            verify = self._verify(cand, vote.undecided, votes, scores, shown)
            with q.timer.add("ours_verify_vote"):
                vote = set_vote(votes, shown, sets)
        common: dict[str, Any] = dict(
            query=q.text,
            global_answers=[r for a in answers for r in a.results()],
            verify_answers=[r for a in verify for r in a.results()],
            global_views=list(views.cameras.names),
            timings=q.timer.seconds,
            config=asdict(cfg),
            set_config=asdict(sets),
            votes=dict(votes),
            vote_scores=scores,
            shown=dict(shown),
        )
        n = e.scene.num_gaussians
        if not vote.accepted:
            empty = np.zeros(n, bool)
            why = _absent_explanation(answers, votes, shown)
            return SetQueryResult(
                **common,
                found=False,
                target_id=None,
                mask3d=empty,
                coarse_mask3d=empty,
                absent=True,
                explanation=why,
                message=f"not found: {why}",
            )
        targets = self._targets(cand, vote.accepted, answers + verify, votes, shown, common)
        mask = np.zeros(n, bool)
        coarse = np.zeros(n, bool)
        for t in targets:
            mask |= t.mask3d
            coarse |= t.coarse_mask3d
        return SetQueryResult(
            **common,
            found=True,
            target_id=targets[0].id,
            mask3d=mask,
            coarse_mask3d=coarse,
            targets=targets,
            explanation=targets[0].explanation,
        )

    # -------------------------------------------------------------------------- stages
    def _global(self) -> tuple[RenderedViews, list[SetViewAnswer], RenderedViews]:
        """The global views (the engine's order) and, when none named anything, the fallback views."""
        e, q, cfg = self.e, self.q, self.q.cfg
        q.stage("global views")
        with q.timer.add("ours_global_views", exclude=ORACLE_KEY):
            cand = e.candidate_views(cfg)
            pos = e.view_order(cfg, cand)[: cfg.n_global]
        answers = self._ask(cand.subset(pos), "global", "ours_vote")
        if not any(a.ids for a in answers) and cfg.fallback_views > 0:
            more = e.fallback_positions(cfg, cand, pos)
            if more:
                answers += self._ask(cand.subset(more), "fallback", "ours_vote")
                pos = pos + more
        return cand, answers, cand.subset(pos)

    def _ask(self, rv: RenderedViews, key: str, ids_key: str) -> list[SetViewAnswer]:
        """One multi-target round on ``rv`` ('mllm_{key}', 'sam_{key}', the intersection to ``ids_key``)."""
        e, q = self.e, self.q
        with q.timer.add(f"ours_{key}_views" if key != "global" else "ours_global_views", exclude=ORACLE_KEY):
            jobs = e.jobs(rv, e.view_contexts(rv, q.timer))
        return e.ask(q, MultiRound(jobs), key, ids_key=ids_key, tail=None).answers

    def _verify(
        self,
        cand: RenderedViews,
        ids: tuple[int, ...],
        votes: Counter[int],
        scores: dict[int, float],
        shown: Counter[int],
    ) -> list[SetViewAnswer]:
        """Close-ups around each undecided id, asked again; their showing and naming of that id add to
        ``shown`` / ``votes`` / ``scores`` in place."""
        e, q, cfg = self.e, self.q, self.q.cfg
        with q.timer.add("ours_verify_views", exclude=ORACLE_KEY):
            cams, owner = [], []
            for c in ids:
                seeing = _seeing(cand, c, cfg.min_id_pixels, None)
                close = e.closeups_around((e.labels == c).cpu().numpy(), seeing, self.sets.verify_views, cfg)
                if close is not None:
                    close.names = [f"setverify_id{c}_{nm}" for nm in close.names]
                    cams.append(close)
                    owner += [c] * len(close)
            rv = e.render_local_scale(cams, [], cfg)
        if rv is None:
            return []
        answers = self._ask(rv, "verify", "ours_verify_vote")
        with q.timer.add("ours_verify_vote"):
            for c, a, m in zip(owner, answers, rv.id_maps, strict=True):
                named = c in a.ids
                if named or int((m == c).sum()) >= shown_pixels(m, cfg.min_id_pixels, self.sets.shown_share):
                    shown[c] += 1
                if named:
                    votes[c] += 1
                    scores[c] = scores.get(c, 0.0) + max(b.score for b in a.boxes if b.target_id == c)
        return answers

    def _local_round(
        self, cand: RenderedViews, ids: tuple[int, ...], coarse: dict[int, np.ndarray]
    ) -> _LocalRound:
        """ONE local round for every target: the candidates seeing each (each rendered once) and its
        close-ups."""
        e, q, cfg = self.e, self.q, self.q.cfg
        out = _LocalRound()
        q.stage("local views")
        with q.timer.add("ours_local_views", exclude=ORACLE_KEY):
            src_all: list[int] = []  # training-camera indices, each rendered once
            close_cams: list[Cameras] = []
            per: dict[int, tuple[list[int], int, int]] = {}
            for t in ids:
                src = _seeing(cand, t, cfg.min_id_pixels, cfg.max_local_views)
                close = e.closeups_around(coarse[t], src, cfg.n_closeups, cfg) if coarse[t].any() else None
                for s in src:
                    if s not in src_all:
                        src_all.append(s)
                start = sum(len(c) for c in close_cams)
                if close is not None:
                    close.names = [f"set_id{t}_{nm}" for nm in close.names]
                    close_cams.append(close)
                per[t] = (src, start, start + (len(close) if close is not None else 0))
            parts = ([e.cameras[src_all]] if src_all else []) + close_cams
            out.views = e.render_local_scale(parts, src_all, cfg)
            if out.views is not None:
                for t, (src, c0, c1) in per.items():
                    out.mine[t] = [src_all.index(s) for s in src] + [len(src_all) + j for j in range(c0, c1)]
        if out.views is not None:
            out.answers = self._ask(out.views, "local", "ours_local_filter")
        return out

    def _targets(
        self,
        cand: RenderedViews,
        ids: tuple[int, ...],
        answers: list[SetViewAnswer],
        votes: Counter[int],
        shown: Counter[int],
        common: dict[str, Any],
    ) -> list[SetTarget]:
        """Coarse masks, ONE local round for every target, and per-target refinement."""
        e, q, cfg = self.e, self.q, self.q.cfg
        with q.timer.add("ours_coarse"):
            coarse = {t: (e.labels == t).cpu().numpy() for t in ids}
        local = self._local_round(cand, ids, coarse) if cfg.use_local else _LocalRound()
        targets = []
        jobs: list[tuple[SetTarget, RefineJob]] = []
        for t in ids:
            label, why = _describe(answers, t)
            tgt = SetTarget(
                id=t,
                mask3d=coarse[t].copy(),
                coarse_mask3d=coarse[t],
                votes=int(votes[t]),
                shown=int(max(shown[t], votes[t])),
                label=label,
                explanation=why,
            )
            if cfg.use_local and coarse[t].any():
                if local.views is None or not local.mine.get(t):
                    tgt.message = "no local view sees the target; coarse mask kept"
                else:
                    job = self._refine_job(tgt, local.views, local.answers, local.mine[t])
                    if job is not None:
                        jobs.append((tgt, job))
            targets.append(tgt)
        if jobs:
            q.stage("refinement")
            with q.timer.add("ours_refine"):
                refined = e.refine_many([j for _, j in jobs], timings=q.timer.seconds, cfg=cfg)
            for (tgt, _), m in zip(jobs, refined, strict=True):
                tgt.mask3d = m
        common["local_answers"] = [r for a in local.answers for r in a.results()]
        common["local_views"] = sorted({v for t in targets for v in t.local_views})
        return targets

    def _refine_job(
        self, tgt: SetTarget, lviews: RenderedViews, local: list[SetViewAnswer], positions: list[int]
    ) -> RefineJob | None:
        """The refinement of ``tgt`` from its local views (None: no view kept; the coarse mask stays):
        per view, the box mask naming it, else the one agreeing best with its rendered coarse region
        (IoU >= ``QueryConfig.min_local_iou``). Sets ``tgt.local_views``."""
        q, cfg, t = self.q, self.q.cfg, tgt.id
        keep, masks = [], []
        with q.timer.add("ours_local_filter"):
            for i in positions:
                region = lviews.id_maps[i] == t
                best, best_iou = None, -1.0
                for b in local[i].boxes:
                    if b.mask is None:
                        continue
                    inter = float((b.mask & region).sum())
                    iou = inter / (float((b.mask | region).sum()) or 1.0)
                    if b.target_id == t:
                        iou += 1.0  # naming the target beats any overlap
                    if iou > best_iou:
                        best, best_iou = b.mask, iou
                if best is not None and best_iou >= cfg.min_local_iou:
                    keep.append(i)
                    masks.append(best)
        if not keep:
            return None
        tgt.local_views = [lviews.cameras.names[i] for i in keep]
        return RefineJob(
            tgt.coarse_mask3d,
            lviews.cameras[keep],
            masks,
            [lviews.id_maps[i] == t for i in keep],
            target_id=t,
        )


# ------------------------------------------------------------------------------------------ helpers


def _seeing(cand: RenderedViews, target: int, min_pixels: int, k: int | None) -> list[int]:
    """Training-camera indices of the candidates showing ``target`` most (at least ``min_pixels``; the
    best one anyway when none does), at most ``k``."""
    seen = sorted(((int((m == target).sum()), i) for i, m in enumerate(cand.id_maps)), reverse=True)
    src = [cand.source[i] for c, i in seen if c >= min_pixels][:k]
    return src or ([cand.source[seen[0][1]]] if seen and k is None else [])


def shown_pixels(id_map: np.ndarray, min_pixels: int, share: float) -> int:
    """The pixel count from which ``id_map`` (H, W) counts as showing an id: ``min_pixels`` or ``share``
    of its pixels, the larger."""
    return max(int(min_pixels), int(np.ceil(share * id_map.size)))


def _tally(
    answers: list[SetViewAnswer], id_maps: list[np.ndarray], min_pixels: int, share: float
) -> tuple[Counter[int], dict[int, float], Counter[int]]:
    """Votes (views naming each id), scores (sum of the best mask share per naming view) and shown
    (views whose id map shows the id with >= :func:`shown_pixels`, or that name it)."""
    votes: Counter[int] = Counter()
    shown: Counter[int] = Counter()
    scores: dict[int, float] = {}
    for a, m in zip(answers, id_maps, strict=True):
        ids, counts = np.unique(m[m > 0], return_counts=True)
        thr = shown_pixels(m, min_pixels, share)
        visible = {int(i) for i, c in zip(ids, counts, strict=True) if c >= thr}
        for i in a.ids:
            votes[i] += 1
            scores[i] = scores.get(i, 0.0) + max(b.score for b in a.boxes if b.target_id == i)
        for i in visible | a.ids:
            shown[i] += 1
    return votes, scores, shown


def _describe(answers: list[SetViewAnswer], t: int) -> tuple[str, str]:
    """The label most boxes naming ``t`` carry, and the first such box's explanation."""
    boxes = [b for a in answers for b in a.boxes if b.target_id == t]
    labels = Counter(b.grounding.label for b in boxes if b.grounding.label)
    label = labels.most_common(1)[0][0] if labels else ""
    return label, next((b.grounding.explanation for b in boxes if b.grounding.explanation), "")


def _absent_explanation(answers: list[SetViewAnswer], votes: Counter[int], shown: Counter[int]) -> str:
    """Why a set query ends not found: the model's most frequent explanation when the views answered
    absent, else which ids were named and how few views agreed."""
    if not votes:
        why = Counter(
            a.grounding.explanation for a in answers if a.grounding.absent and a.grounding.explanation
        )
        if why:
            return why.most_common(1)[0][0]
        return "no view named any object (every answer was absent or unusable)"
    parts = [f"id {i} in {v} of {max(shown[i], v)} views showing it" for i, v in votes.most_common(3)]
    return "no object was named in enough of the views that show it (" + "; ".join(parts) + ")"
