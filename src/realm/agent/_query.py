"""Global-to-local spatial grounding: from a sentence to a refined 3D mask."""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import numpy as np
import torch

from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult
from realm.agent._oracle import GroundTruthSource
from realm.agent._pipeline import Answers, RoundOutcome, TailRule, ViewJob, run_round, vote_decided
from realm.agent._prepare import StagePrep
from realm.agent._refine import RefineJob, refine_masks
from realm.agent._robust import spatial_core
from realm.agent._timing import ORACLE_KEY, StageTimer
from realm.agent._views import (
    closeup_cameras,
    estimate_up,
    kmeans_representatives,
    random_views,
    top_by_distinct_ids,
)
from realm.field import IdentityField
from realm.models._accounting import QueryAccounting
from realm.models._types import BoxSegmenter, Grounder, ViewContext
from realm.scene import Cameras, GaussianScene


@dataclass
class RenderedViews:
    """Renders of some cameras at the MLLM's resolution: RGB (C,H,W,3) uint8 and id maps (C,H,W)."""

    cameras: Cameras
    images: list[np.ndarray]
    id_maps: list[np.ndarray]
    source: list[int]
    """Index of each view in the training cameras (-1 for synthesised close-ups)."""

    def subset(self, pos: list[int]) -> RenderedViews:
        """The views at positions ``pos``."""
        return RenderedViews(
            self.cameras[pos],
            [self.images[p] for p in pos],
            [self.id_maps[p] for p in pos],
            [self.source[p] for p in pos],
        )

    @staticmethod
    def concat(parts: list[RenderedViews]) -> RenderedViews:
        """The views of ``parts``, in order."""
        return RenderedViews(
            Cameras.concat([p.cameras for p in parts]),
            [im for p in parts for im in p.images],
            [m for p in parts for m in p.id_maps],
            [s for p in parts for s in p.source],
        )


@dataclass(kw_only=True)
class QueryResult:
    """The outcome of one query (built with keywords only; :meth:`to_json` is its ``result.json`` form).

    Schema: ``query`` (the sentence), ``found``, ``target_id`` (the identity field's id, or None),
    ``mask3d`` / ``coarse_mask3d`` ((N,) bool per Gaussian), the global vote (``votes``,
    ``vote_scores``), every 2D answer (``global_answers``, ``verify_answers``, ``local_answers``, as
    :class:`LMSegResult`), the views used (``global_views``, ``local_views``), ``timings`` (seconds per
    stage), ``config`` (the :class:`QueryConfig` as a dict) and ``message`` (why not found, or a note).
    """

    query: str
    """The sentence asked."""
    found: bool
    """Whether a target was chosen."""
    target_id: int | None
    """The identity field's id of the target (None when not found)."""
    mask3d: np.ndarray
    """(N,) bool refined per-Gaussian mask (all False when not found)."""
    coarse_mask3d: np.ndarray
    """(N,) bool mask from the classifier alone."""
    votes: dict[int, int] = field(default_factory=dict)
    """Field id -> number of global (and verification) views whose answer named it."""
    vote_scores: dict[int, float] = field(default_factory=dict)
    """Field id -> sum of those answers' mask shares."""
    global_answers: list[LMSegResult] = field(default_factory=list)
    """Answers of the global (and fallback) views."""
    local_answers: list[LMSegResult] = field(default_factory=list)
    """Answers of the local views and close-ups."""
    global_views: list[str] = field(default_factory=list)
    """Names of the global (and fallback) views asked."""
    local_views: list[str] = field(default_factory=list)
    """Names of the local views whose masks refined the 3D mask."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage; 'mllm_*' are grounder time, 'sam_*' segmenter time, 'ours_*' everything else."""
    config: dict[str, Any] = field(default_factory=dict)
    """The :class:`QueryConfig` of this query, as a dict."""
    message: str = ""
    """Why the query was not found, or a note on a fallback taken."""
    verify_answers: list[LMSegResult] = field(default_factory=list)
    """Answers of the verification close-ups (empty when the global vote was clear)."""
    accounting: dict[str, Any] = field(default_factory=dict)
    """What the query cost in model calls (:meth:`realm.models.QueryAccounting.summary`: MLLM calls,
    sequential rounds and their spans, images and sizes sent, tokens, SAM calls, seconds per stage)."""
    route: str = "mllm"
    """Which path answered: "mllm" (MLLM grounding + box segmenter) or "concept" (a concept segmenter,
    no MLLM call; ``realm.agent._route``)."""
    route_reason: str = ""
    """Why the router chose that path (the rule's reason, or the ``--route`` override)."""

    def to_json(self) -> dict[str, Any]:
        """The JSON form written as ``result.json`` (masks as counts)."""
        return {
            "query": self.query,
            "found": self.found,
            "target_id": self.target_id,
            "message": self.message,
            "num_gaussians": int(self.mask3d.size),
            "mask_gaussians": int(self.mask3d.sum()),
            "coarse_mask_gaussians": int(self.coarse_mask3d.sum()),
            "votes": {str(k): v for k, v in self.votes.items()},
            "vote_scores": {str(k): round(v, 4) for k, v in self.vote_scores.items()},
            "global_views": self.global_views,
            "local_views": self.local_views,
            "global_answers": [a.summary() for a in self.global_answers],
            "local_answers": [a.summary() for a in self.local_answers],
            "verify_answers": [a.summary() for a in self.verify_answers],
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "accounting": self.accounting,
            "route": self.route,
            "route_reason": self.route_reason,
            "config": self.config,
        }


@dataclass
class _Query:
    """One query in flight: the sentence, its configuration, the models, the stage callback, the timer."""

    text: str
    cfg: QueryConfig
    grounder: Grounder
    segmenter: BoxSegmenter
    stage: Callable[[str], None]
    timer: StageTimer
    acc: QueryAccounting = field(default_factory=QueryAccounting)
    """The query's model calls (active while it runs)."""
    prep: StagePrep = field(default_factory=lambda: StagePrep(enabled=False))
    """The next stage's renders, started while a round is in flight (``QueryConfig.prepare_next``)."""
    unseen_global: int = 0
    """Global (and fallback) replies the tail rule dropped: votes that might have gone to the runner-up."""


def _no_stage(_: str) -> None:
    return None


def _fit_max_side(cams: Cameras, max_side: int) -> Cameras:
    s = min(1.0, max_side / float(max(int(cams.width.max()), int(cams.height.max()))))
    return cams.scaled(s) if s < 1.0 else cams


class QueryEngine:
    """Runs queries on one scene and identity field; caches what does not depend on the query
    (candidate views, their renders and id maps, per-Gaussian labels), so later queries skip it.

    ``ground_truth``: renders the true id maps of any view, for SIMULATED models only (evaluation); the
    engine then hands each view's :class:`ViewContext` to the models (real models ignore it).
    ``cfg`` is the default of :meth:`run`; a call's own ``cfg=`` applies to that call only.
    """

    def __init__(
        self,
        scene: GaussianScene,
        field_: IdentityField,
        cameras: Cameras,
        *,
        cfg: QueryConfig = QueryConfig(),
        backend: str = "auto",
        ground_truth: GroundTruthSource | None = None,
    ):
        field_.check_scene(scene)
        self.scene = scene
        self.field = field_.to(scene.device)
        self.cameras = cameras
        self.cfg = cfg
        self.backend = backend
        self.ground_truth = ground_truth
        """Ground-truth id maps, only for simulated models (evaluation); None for real models."""
        self._labels: torch.Tensor | None = None
        self._global: dict[tuple, RenderedViews] = {}
        self._up = estimate_up(cameras)

    def _clock(self) -> float:
        """Wall clock, after waiting for queued GPU work (so stage timings are real)."""
        if self.scene.device.type == "cuda":
            torch.cuda.synchronize(self.scene.device)
        return time.perf_counter()

    # ------------------------------------------------------------------ cached pieces
    @property
    def labels(self) -> torch.Tensor:
        """(N,) int64 identity-field label of every Gaussian (cached)."""
        if self._labels is None:
            with torch.no_grad():
                self._labels = self.field.gaussian_labels()
        return self._labels

    @torch.no_grad()
    def render_views(
        self, cams: Cameras, source: list[int], *, cfg: QueryConfig | None = None
    ) -> RenderedViews:
        """RGB renders and field id maps of ``cams`` (longer side at most ``cfg.render_max_side``)."""
        from realm.render import render

        cfg = cfg or self.cfg
        cams = _fit_max_side(cams, cfg.render_max_side)
        # one batched call per distinct size
        sizes: dict[tuple[int, int], list[int]] = {}
        for i in range(len(cams)):
            sizes.setdefault((int(cams.width[i]), int(cams.height[i])), []).append(i)
        images: list[np.ndarray] = [np.empty(0, np.uint8)] * len(cams)
        ids: list[np.ndarray] = [np.empty(0, np.int32)] * len(cams)
        for idx in sizes.values():
            out = render(
                self.scene,
                cams[idx],
                features=self.field.features,
                rgb=True,
                depth="none",
                backend=self.backend,
            )
            assert out.features is not None and out.colors is not None
            lab = self.field.classify(out.features).argmax(-1) + 1
            lab[out.alpha[..., 0] < cfg.min_alpha] = 0
            rgb = (out.colors.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
            lab_np = lab.cpu().numpy().astype(np.int32)
            for j, i in enumerate(idx):
                images[i], ids[i] = rgb[j], lab_np[j]
        return RenderedViews(cams, images, ids, source)

    def candidate_views(self, cfg: QueryConfig | None = None) -> RenderedViews:
        """The cluster representatives (or random views), rendered; cached per configuration."""
        cfg = cfg or self.cfg
        key = (cfg.view_sampling, cfg.n_cluster, cfg.direction_weight, cfg.render_max_side, cfg.seed)
        if key not in self._global:
            if cfg.view_sampling == "kmeans":
                idx = kmeans_representatives(
                    self.cameras, cfg.n_cluster, seed=cfg.seed, direction_weight=cfg.direction_weight
                )
            else:
                idx = random_views(len(self.cameras), cfg.n_cluster, seed=cfg.seed)
            self._global[key] = self.render_views(self.cameras[idx], idx, cfg=cfg)
        return self._global[key]

    def view_contexts(self, rv: RenderedViews, timer: StageTimer | None = None) -> list[ViewContext | None]:
        """Ground truth of each rendered view for simulated models (None each without ``ground_truth``);
        timed as 'oracle_gt', evaluation overhead not counted as realm's own time."""
        if self.ground_truth is None:
            return [None] * len(rv.images)
        timer = timer or StageTimer(self._clock)
        with timer.add(ORACLE_KEY):
            gt = self.ground_truth.id_maps(rv.cameras)
        return [ViewContext(key=n, gt_ids=g) for n, g in zip(rv.cameras.names, gt, strict=True)]

    # ------------------------------------------------------------------ the query
    def run(
        self,
        query: str,
        grounder: Grounder,
        segmenter: BoxSegmenter,
        *,
        cfg: QueryConfig | None = None,
        on_stage: Callable[[str], None] | None = None,
    ) -> QueryResult:
        """Ground ``query``: global stage (with fallback views), vote (with verification close-ups when
        close), coarse mask, local stage and refinement. ``cfg`` (default: the engine's) applies to this
        call only; ``on_stage`` is told each stage's name."""
        q = _Query(
            query, cfg or self.cfg, grounder, segmenter, on_stage or _no_stage, StageTimer(self._clock)
        )
        _ = self.labels  # cached before a preparation thread may read it
        t_all = self._clock()
        with q.acc.activate(), StagePrep(enabled=q.cfg.prepare_next, clock=self._clock) as q.prep:
            result = self._stages(q)
        for k, v in q.prep.seconds.items():  # the preparation thread's seconds (not in 'ours_total')
            q.timer.book(k, v)
        q.timer.finish(self._clock() - t_all)
        result.accounting = q.acc.summary()
        return result

    def _stages(self, q: _Query) -> QueryResult:
        cfg, n = q.cfg, self.scene.num_gaussians
        cand, answers, asked, pos = self._global_stage(q)
        tried_fallback = len(asked) > len(pos)
        if (
            not any(a.target_id is not None for a in answers)
            and cfg.use_global
            and cfg.fallback_views > 0
            and not tried_fallback
        ):
            more, fb_cams = self._fallback_stage(q, cand, pos)
            answers = answers + more
            if fb_cams is not None:
                asked = Cameras.concat([asked, fb_cams])
        with q.timer.add("ours_vote"):
            votes, scores = _vote(answers)
        common: dict[str, Any] = dict(
            query=q.text, global_answers=answers, global_views=list(asked.names), timings=q.timer.seconds
        )
        common["config"] = asdict(cfg)
        if not votes:
            empty = np.zeros(n, bool)
            return QueryResult(
                **common,
                found=False,
                target_id=None,
                mask3d=empty,
                coarse_mask3d=empty,
                message="not found: no global view grounded the query",
            )
        verify: list[LMSegResult] = []
        folded: tuple[int, tuple[RenderedViews, list[LMSegResult], list[int]] | None] | None = None
        if self._undecided(votes, cfg, unseen=q.unseen_global):
            q.stage("verification close-ups (MLLM)")
            if cfg.fold_verification and cfg.use_local:
                verify, folded = self._verify_local_stage(q, votes, scores, cand)
            else:
                verify = self._verify_stage(q, votes, scores, cand)
        target = _leader(votes, scores)
        with q.timer.add("ours_coarse"):
            coarse = self._coarse(target, cfg)
        common.update(
            found=True,
            target_id=target,
            coarse_mask3d=coarse,
            votes=dict(votes),
            vote_scores=scores,
            verify_answers=verify,
        )
        if not cfg.use_local or coarse.sum() == 0:
            return QueryResult(**common, mask3d=coarse.copy())
        if folded is not None and folded[0] == target:
            local = folded[1]  # the leader held: its local views were asked with the close-ups
        else:
            local = self._local_stage(q, cand, target, coarse)
        if local is None:
            return QueryResult(
                **common, mask3d=coarse.copy(), message="no local view sees the target; coarse mask kept"
            )
        lviews, lanswers, keep = local
        q.stage("refinement")
        with q.timer.add("ours_refine"), q.acc.stage("refine"):
            refined = self._refinement_stage(q, coarse, lviews, lanswers, keep, target)
        return QueryResult(
            **common,
            mask3d=refined,
            local_answers=lanswers,
            local_views=[lviews.cameras.names[i] for i in keep],
        )

    # ------------------------------------------------------------------ stages
    def _global_stage(self, q: _Query) -> tuple[RenderedViews, list[LMSegResult], Cameras, list[int]]:
        """The candidate views (cached), the global views' answers, cameras and candidate positions.

        Fallback views may be asked in the same round (``QueryConfig.fallback_after``); they then come
        after the global ones in the answers and cameras, and only when no global view grounded the
        query. Outstanding replies are dropped once the vote is decided (``QueryConfig.drop_decided``)."""
        cfg = q.cfg
        q.stage("global views")
        with q.timer.add("ours_global_views", exclude=ORACLE_KEY):
            cand = self.candidate_views(cfg)
            if cfg.use_global:
                if cfg.topk_ids:
                    pos = top_by_distinct_ids(cand.id_maps, cfg.n_global, min_pixels=cfg.min_id_pixels)
                else:
                    pos = list(range(min(cfg.n_global, len(cand.images))))
            else:
                qseed = int(hashlib.sha256(f"{cfg.seed}:{q.text}".encode()).hexdigest()[:8], 16)
                pos = [int(np.random.default_rng(qseed).integers(len(cand.images)))]
            asked = cand.subset(pos)
            contexts = self.view_contexts(asked, q.timer)
        n_glob = len(pos)
        fb_views: list[RenderedViews] = []

        def extend(ans: Answers, outstanding: set[int]) -> list[ViewJob]:
            if not cfg.use_global or cfg.fallback_views <= 0:
                return []
            glob = [a for i, a in ans.items() if i < n_glob]
            if len(glob) < cfg.fallback_after * n_glob or any(a.target_id is not None for a in glob):
                return []
            more = self._fallback_positions(cfg, cand, pos)
            if not more:
                return []
            fb = cand.subset(more)
            fb_views.append(fb)
            return self._jobs(fb, self.view_contexts(fb, q.timer), "fallback")

        margin = self._decide_margin(cfg)

        def decide(ans: Answers, outstanding: set[int]) -> bool:
            if not cfg.drop_decided:
                return False
            out_g = sum(i < n_glob for i in outstanding)
            glob = [a for i, a in ans.items() if i < n_glob]
            if any(a.target_id is not None for a in glob):
                # fallback answers would be discarded now; global ones decide when the margin holds
                return out_g == 0 or vote_decided(_vote(glob)[0], out_g, margin=margin)
            if out_g:
                return False
            return vote_decided(
                _vote([a for i, a in ans.items() if i >= n_glob])[0], len(outstanding), margin=margin
            )

        def observe(ans: Answers, outstanding: set[int]) -> None:
            glob = [a for i, a in ans.items() if i < n_glob]
            counted = glob if any(a.target_id is not None for a in glob) else list(ans.values())
            self._prepare_local(q, cand, *_vote(counted))

        with q.acc.stage("global"):
            rnd = self._round(
                q,
                self._jobs(asked, contexts),
                "global",
                ids_key="ours_vote",
                decide=decide,
                extend=extend,
                observe=observe,
                tail=self._tail_rule(cfg, global_round=True),
            )
        q.unseen_global += len(rnd.tail_dropped)
        answers = rnd.answers[:n_glob]
        cams = asked.cameras
        if fb_views and not any(a.target_id is not None for a in answers):
            answers = rnd.answers
            cams = Cameras.concat([cams, fb_views[0].cameras])
        return cand, answers, cams, pos

    def _fallback_positions(self, cfg: QueryConfig, cand: RenderedViews, asked: list[int]) -> list[int]:
        """The next ``fallback_views`` candidates by distinct ids (or in order), skipping ``asked``."""
        if cfg.topk_ids:
            order = top_by_distinct_ids(cand.id_maps, len(cand.images), min_pixels=cfg.min_id_pixels)
        else:
            order = list(range(len(cand.images)))
        skip = set(asked)
        return [p for p in order if p not in skip][: cfg.fallback_views]

    def _fallback_stage(
        self, q: _Query, cand: RenderedViews, asked: list[int]
    ) -> tuple[list[LMSegResult], Cameras | None]:
        """Up to ``fallback_views`` further candidates, asked when no global view grounded the query."""
        cfg = q.cfg
        more = self._fallback_positions(cfg, cand, asked)
        if not more:
            return [], None
        with q.timer.add("ours_fallback_views", exclude=ORACLE_KEY):
            fb = cand.subset(more)
            contexts = self.view_contexts(fb, q.timer)
        margin = self._decide_margin(cfg)

        def decide(ans: Answers, outstanding: set[int]) -> bool:
            return cfg.drop_decided and vote_decided(
                _vote(list(ans.values()))[0], len(outstanding), margin=margin
            )

        def observe(ans: Answers, outstanding: set[int]) -> None:
            self._prepare_local(q, cand, *_vote(list(ans.values())))

        with q.acc.stage("fallback"):
            rnd = self._round(
                q,
                self._jobs(fb, contexts),
                "fallback",
                ids_key="ours_vote",
                decide=decide,
                observe=observe,
                tail=self._tail_rule(cfg, global_round=True),
            )
        q.unseen_global += len(rnd.tail_dropped)
        return rnd.answers, fb.cameras

    def _verify_views(
        self, q: _Query, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
    ) -> tuple[RenderedViews | None, list[int]]:
        """Close-ups around each leading candidate id (rendered) and the candidates, by rank."""
        ranked = sorted(votes, key=lambda k: (votes[k], scores[k], -k), reverse=True)[
            : q.cfg.verify_candidates
        ]
        with q.timer.add("ours_verify_views"):
            rv = q.prep.run(
                ("verify", tuple(ranked)), partial(self._render_verify_views, q.cfg, cand, ranked)
            )
        return rv, ranked

    def _render_verify_views(
        self, cfg: QueryConfig, cand: RenderedViews, ranked: list[int]
    ) -> RenderedViews | None:
        """The close-ups around each of the ``ranked`` candidate ids, rendered (None: none placed)."""
        cams = []
        for c in ranked:
            seen = sorted(((int((m == c).sum()), i) for i, m in enumerate(cand.id_maps)), reverse=True)
            src = [cand.source[i] for n_px, i in seen if n_px >= cfg.min_id_pixels] or [
                cand.source[seen[0][1]]
            ]
            close = self._closeups_around((self.labels == c).cpu().numpy(), src, cfg.verify_views, cfg)
            if close is not None:
                close.names = [f"verify_id{c}_{n}" for n in close.names]  # unique per render
                cams.append(close)
        return self._render_local_scale(cams, [], cfg)

    def _render_local_scale(
        self, parts: list[Cameras], source: list[int], cfg: QueryConfig
    ) -> RenderedViews | None:
        """The cameras of ``parts`` at ``local_scale``, rendered (None: no camera); ``source`` gives the
        training index of the first ones (the rest are synthesised close-ups)."""
        if not parts:
            return None
        cams = Cameras.concat(parts)
        if cfg.local_scale != 1.0:
            cams = cams.scaled(cfg.local_scale)
        return self.render_views(cams, source + [-1] * (len(cams) - len(source)), cfg=cfg)

    def _apply_verify(
        self,
        q: _Query,
        answers: list[LMSegResult],
        ranked: list[int],
        votes: Counter[int],
        scores: dict[int, float],
    ) -> None:
        """Add the close-ups' answers for the ranked candidates to ``votes`` and ``scores`` in place."""
        with q.timer.add("ours_verify_vote"):
            _add_verify_votes(votes, scores, answers, ranked)

    def _observe_verify(
        self,
        q: _Query,
        cand: RenderedViews,
        votes: Counter[int],
        scores: dict[int, float],
        ranked: list[int],
        n_verify: int,
    ) -> Callable[[Answers, set[int]], None]:
        """A round's ``observe`` hook that renders the local views of the leader after the close-ups
        answered so far (jobs ``0..n_verify-1``) voted (a copy of the votes: they apply after the round)."""

        def observe(ans: Answers, outstanding: set[int]) -> None:
            v, s = Counter(votes), dict(scores)
            _add_verify_votes(v, s, [a for i, a in ans.items() if i < n_verify], ranked)
            self._prepare_local(q, cand, v, s)

        return observe

    def _verify_stage(
        self, q: _Query, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
    ) -> list[LMSegResult]:
        """Close-ups around each leading candidate id, asked again; their answers for those candidates
        add to ``votes`` and ``scores`` in place. A close-up of a wrong candidate shows the true target
        when it is nearby (and is answered 'not found' when it is not), one of the right candidate shows
        it large."""
        rv, ranked = self._verify_views(q, votes, scores, cand)
        if rv is None:
            return []
        with q.timer.add("ours_verify_views", exclude=ORACLE_KEY):
            contexts = self.view_contexts(rv, q.timer)
        observe = self._observe_verify(q, cand, votes, scores, ranked, len(rv.images))
        with q.acc.stage("verify"):
            jobs = self._jobs(rv, contexts)
            answers = self._round(
                q, jobs, "verify", ids_key="ours_verify_vote", observe=observe, tail=self._tail_rule(q.cfg)
            ).answers
        self._apply_verify(q, answers, ranked, votes, scores)
        return answers

    def _verify_local_stage(
        self, q: _Query, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
    ) -> tuple[list[LMSegResult], tuple[int, tuple[RenderedViews, list[LMSegResult], list[int]] | None]]:
        """Verification folded into the local round: the close-ups of :meth:`_verify_stage` and the local
        views of the current leader, asked together. The close-ups' votes apply exactly as in
        :meth:`_verify_stage`; returns their answers and (leader, its local stage result) for the caller
        to use when the leader still wins after them."""
        leader = _leader(votes, scores)
        rv, ranked = self._verify_views(q, votes, scores, cand)
        coarse = self._coarse(leader, q.cfg)
        local = self._local_views(q, cand, leader, coarse) if coarse.sum() > 0 else None
        with q.timer.add("ours_verify_views", exclude=ORACLE_KEY):
            jobs = [] if rv is None else self._jobs(rv, self.view_contexts(rv, q.timer), "verify")
        n_v = len(jobs)
        if local is not None:
            with q.timer.add("ours_local_views", exclude=ORACLE_KEY):
                jobs += self._jobs(local, self.view_contexts(local, q.timer), "local")
        if not jobs:
            return [], (leader, None)
        q.stage("local views")
        observe = self._observe_verify(q, cand, votes, scores, ranked, n_v)
        with q.acc.stage("verify+local"):
            rnd = self._round(
                q, jobs, "local", ids_key="ours_local_filter", observe=observe, tail=self._tail_rule(q.cfg)
            )
        verify = rnd.answers[:n_v]
        self._apply_verify(q, verify, ranked, votes, scores)
        if local is None:
            return verify, (leader, None)
        lanswers = rnd.answers[n_v:]
        return verify, (leader, (local, lanswers, self._local_filter(q, local, lanswers, leader)))

    def _local_views(
        self, q: _Query, cand: RenderedViews, target: int, coarse: np.ndarray
    ) -> RenderedViews | None:
        """Target-seeing candidates plus close-ups around the target, rendered (None: no view sees it);
        taken from the preparation thread when a round already started them (``prepare_next``)."""
        with q.timer.add("ours_local_views"):
            return q.prep.run(
                ("local", target), partial(self._render_local_views, q.cfg, cand, target, coarse)
            )

    def _render_local_views(
        self, cfg: QueryConfig, cand: RenderedViews, target: int, coarse: np.ndarray | None = None
    ) -> RenderedViews | None:
        """:meth:`_local_views`' renders, a pure function of ``target`` (``coarse``: its coarse mask,
        :meth:`_coarse`, when already computed)."""
        if coarse is None:
            coarse = self._coarse(target, cfg)
        seen = [(int((m == target).sum()), i) for i, m in enumerate(cand.id_maps)]
        seen_pos = [i for c, i in sorted(seen, reverse=True) if c >= cfg.min_id_pixels][: cfg.max_local_views]
        src_idx = [cand.source[i] for i in seen_pos]
        lcams_list = [self.cameras[src_idx]] if src_idx else []
        close = self._closeups_around(coarse, src_idx, cfg.n_closeups, cfg)
        if close is not None:
            lcams_list.append(close)
        return self._render_local_scale(lcams_list, src_idx, cfg)

    def _prepare_local(
        self, q: _Query, cand: RenderedViews, votes: Counter[int], scores: dict[int, float]
    ) -> None:
        """Start rendering the leader's local views when it leads by ``prepare_lead`` votes (a guess: the
        local stage takes them only when the leader is the target)."""
        cfg = q.cfg
        if not q.prep.enabled or not cfg.use_local or not votes:
            return
        ranked = sorted(votes.values(), reverse=True) + [0]
        if ranked[0] - ranked[1] < max(1, cfg.prepare_lead):
            return
        leader = _leader(votes, scores)
        if not (self.labels == leader).any():
            return
        fn = partial(self._render_local_views, cfg, cand, leader)
        q.prep.start(("local", leader), fn, supersedes=lambda key: key[0] == "local")

    def _local_filter(
        self, q: _Query, local: RenderedViews, lanswers: list[LMSegResult], target: int
    ) -> list[int]:
        """Positions of the local answers whose masks agree with the target's rendered region."""
        with q.timer.add("ours_local_filter"):
            keep = []
            for i, a in enumerate(lanswers):
                if a.mask is None:
                    continue
                region = local.id_maps[i] == target
                inter = float((a.mask & region).sum())
                union = float((a.mask | region).sum()) or 1.0
                if a.target_id == target or inter / union >= q.cfg.min_local_iou:
                    keep.append(i)
        return keep

    def _local_stage(
        self, q: _Query, cand: RenderedViews, target: int, coarse: np.ndarray
    ) -> tuple[RenderedViews, list[LMSegResult], list[int]] | None:
        """Target-seeing candidates plus close-ups, asked again; returns the views, their answers and the
        positions whose masks agree with the target (None when no view sees the target)."""
        q.stage("local views")
        local = self._local_views(q, cand, target, coarse)
        if local is None:
            return None
        with q.timer.add("ours_local_views", exclude=ORACLE_KEY):
            contexts = self.view_contexts(local, q.timer)
        with q.acc.stage("local"):
            jobs = self._jobs(local, contexts)
            tail = self._tail_rule(q.cfg)
            lanswers = self._round(q, jobs, "local", ids_key="ours_local_filter", tail=tail).answers
        return local, lanswers, self._local_filter(q, local, lanswers, target)

    def _refinement_stage(
        self,
        q: _Query,
        coarse: np.ndarray,
        local: RenderedViews,
        answers: list[LMSegResult],
        keep: list[int],
        target: int,
    ) -> np.ndarray:
        """The refined 3D mask from the kept local masks (the coarse one when none is kept)."""
        if not keep:
            return coarse.copy()
        masks = [answers[i].mask for i in keep]
        refined = self.refine(
            coarse,
            local.cameras[keep],
            [m for m in masks if m is not None],
            [local.id_maps[i] == target for i in keep],
            timings=q.timer.seconds,
            target_id=target,
            cfg=q.cfg,
        )
        return self._spatial_core(refined, q.cfg)

    @staticmethod
    def _jobs(rv: RenderedViews, contexts: list[ViewContext | None], stage: str = "") -> list[ViewJob]:
        return [
            ViewJob(rv.cameras.names[i], rv.images[i], rv.id_maps[i], contexts[i], stage)
            for i in range(len(rv.images))
        ]

    def _round(self, q: _Query, jobs: list[ViewJob], key: str, *, ids_key: str, **hooks: Any) -> RoundOutcome:
        """One MLLM round (:func:`realm.agent._pipeline.run_round`: each reply goes on to SAM and the
        id intersection as it arrives). Booked as 'sam_{key}' (segmenter), ``ids_key`` (intersection)
        and 'mllm_{key}' (the rest of the round's wall time: waiting for replies not hidden by SAM)."""
        cfg = q.cfg
        q.stage(f"{key} grounding (MLLM)")
        oracle0 = q.timer.seconds.get(ORACLE_KEY, 0.0)  # speculative views' ground truth, inside the round
        rnd = run_round(
            q.grounder,
            q.segmenter,
            q.text,
            jobs,
            concurrency=cfg.concurrency,
            call_timeout_s=cfg.call_timeout_s,
            deadline_s=cfg.round_deadline_s,
            **hooks,
        )
        inner = q.timer.seconds.get(ORACLE_KEY, 0.0) - oracle0
        q.timer.book(f"mllm_{key}", max(0.0, rnd.wall_s - rnd.sam_s - rnd.ids_s - inner))
        q.timer.book(f"sam_{key}", rnd.sam_s)
        q.timer.book(ids_key, rnd.ids_s)
        return rnd

    @staticmethod
    def _tail_rule(cfg: QueryConfig, *, global_round: bool = False) -> TailRule | None:
        """The slow-tail rule of the local and verification rounds (``QueryConfig.drop_tail``) and, with
        ``global_round``, of the global and fallback rounds (also ``drop_tail_global``); None: off."""
        on = cfg.drop_tail and (cfg.drop_tail_global or not global_round)
        return TailRule(cfg.tail_quorum, cfg.tail_grace) if on else None

    def _decide_margin(self, cfg: QueryConfig) -> int:
        """Votes the leader must keep ahead for outstanding replies to be dropped (``verify_margin`` when
        verification can run, else 1)."""
        verifies = cfg.verify_margin > 0 and cfg.use_global and cfg.verify_views > 0
        return max(1, cfg.verify_margin) if verifies else 1

    def _closeups_around(
        self, mask3d: np.ndarray, source: list[int], n: int, cfg: QueryConfig | None = None
    ) -> Cameras | None:
        """``n`` close-ups (from the ``source`` training cameras) of the Gaussians in ``mask3d``: aimed at
        their median centre, sized by the 90th percentile of their distances to it."""
        cfg = cfg or self.cfg
        means = self.scene.means[torch.as_tensor(mask3d, device=self.scene.device)].detach().cpu().numpy()
        if len(means) == 0:
            return None
        center = np.median(means, axis=0)
        extent = float(np.percentile(np.linalg.norm(means - center, axis=1), 90)) if len(means) > 1 else 0.05
        return closeup_cameras(
            self.cameras, source, center, max(extent, 1e-3), fill=cfg.closeup_fill, n=n, up=self._up
        )

    def _coarse(self, target: int, cfg: QueryConfig) -> np.ndarray:
        """(N,) bool coarse mask of field id ``target`` (its Gaussians, ``QueryConfig.spatial_core``)."""
        return self._spatial_core((self.labels == target).cpu().numpy(), cfg)

    def _spatial_core(self, mask3d: np.ndarray, cfg: QueryConfig) -> np.ndarray:
        """``mask3d`` without the Gaussians apart from its body (floaters; ``QueryConfig.spatial_core``)."""
        if not cfg.spatial_core:
            return mask3d
        return spatial_core(self.scene.means.detach().cpu().numpy(), mask3d)

    def _undecided(self, votes: Counter[int], cfg: QueryConfig | None = None, *, unseen: int = 0) -> bool:
        """True when the global vote is too close to trust (see ``QueryConfig.verify_margin``): the
        leader is less than ``verify_margin`` votes ahead, counting ``unseen`` dropped replies as votes
        for the runner-up (for no one else when only one id has votes)."""
        cfg = cfg or self.cfg
        m = cfg.verify_margin
        if m <= 0 or not cfg.use_global or cfg.verify_views <= 0:
            return False
        ranked = sorted(votes.values(), reverse=True)
        if len(ranked) < 2 and unseen == 0:
            return False
        runner_up = ranked[1] if len(ranked) > 1 else 0
        return ranked[0] - runner_up - unseen < m

    # ------------------------------------------------------------------ refinement
    def refine(
        self,
        coarse: np.ndarray,
        cams: Cameras,
        masks: list[np.ndarray],
        regions: list[np.ndarray],
        *,
        timings: dict[str, float] | None = None,
        target_id: int | None = None,
        cfg: QueryConfig | None = None,
    ) -> np.ndarray:
        """:func:`realm.agent._refine.refine_mask` on this engine's scene and field."""
        job = RefineJob(coarse, cams, masks, regions, target_id)
        return self.refine_many([job], timings=timings, cfg=cfg)[0]

    def refine_many(
        self,
        jobs: Sequence[RefineJob],
        *,
        timings: dict[str, float] | None = None,
        cfg: QueryConfig | None = None,
    ) -> list[np.ndarray]:
        """:func:`realm.agent._refine.refine_masks` (several targets, one optimisation) on this engine's
        scene and field."""
        return refine_masks(
            self.scene,
            self.field,
            jobs,
            cfg=cfg or self.cfg,
            backend=self.backend,
            timings=timings,
            clock=self._clock,
        )


def _leader(votes: Counter[int], scores: dict[int, float]) -> int:
    """The id that wins ``votes`` (ties: the higher score, then the lower id)."""
    return max(votes, key=lambda k: (votes[k], scores[k], -k))


def _add_verify_votes(
    votes: Counter[int], scores: dict[int, float], answers: list[LMSegResult], ranked: list[int]
) -> None:
    """Add the close-up ``answers`` that name one of the ``ranked`` candidates to ``votes`` and ``scores``
    in place: verification decides among the candidates (an id a close-up's mask names that no global
    view voted for is more likely the field's reading of an unfamiliar viewpoint than a new target)."""
    for a in answers:
        if a.target_id in ranked:
            votes[a.target_id] += 1
            scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score


def _vote(answers: list[LMSegResult]) -> tuple[Counter[int], dict[int, float]]:
    """Votes (answers naming each id) and scores (sum of their mask shares) of ``answers``."""
    votes: Counter[int] = Counter()
    scores: dict[int, float] = {}
    for a in answers:
        if a.target_id is not None:
            votes[a.target_id] += 1
            scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score
    return votes, scores
