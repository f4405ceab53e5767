"""Global-to-local spatial grounding: from a sentence to a refined 3D mask."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import torch

from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult
from realm.agent._oracle import GroundTruthSource
from realm.agent._prepare import StagePrep
from realm.agent._refine import RefineJob, refine_masks
from realm.agent._round import RoundLimits, RoundOutcome, Stage, TailRule, ViewJob, run_round
from realm.agent._timing import ORACLE_KEY, StageTimer
from realm.agent._view_cache import ViewCache
from realm.agent._views import (
    closeup_cameras,
    estimate_up,
    kmeans_representatives,
    random_views,
    top_by_distinct_ids,
)
from realm.field import IdentityField
from realm.models import BoxSegmenter, Grounder, QueryAccounting, ViewContext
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
class QueryRun:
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


def no_stage(_: str) -> None:
    """An ``on_stage`` callback that ignores the stage names."""
    return None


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
        self.views = ViewCache()
        """Every view rendered for this scene and field, by camera (:meth:`prepare` fills it)."""
        self._up = estimate_up(cameras)

    def clock(self) -> float:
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

    def render_views(
        self, cams: Cameras, source: list[int], *, cfg: QueryConfig | None = None
    ) -> RenderedViews:
        """RGB renders and field id maps of ``cams`` (longer side at most ``cfg.render_max_side``); a view
        rendered before for this field is taken from :attr:`views` (:class:`ViewCache`)."""
        cfg = cfg or self.cfg
        cams = cams.fit_max_side(cfg.render_max_side)
        images, ids = self.views.render(cams, cfg.min_alpha, partial(self._render_uncached, cfg=cfg))
        return RenderedViews(cams, images, ids, source)

    @torch.no_grad()
    def _render_uncached(
        self, cams: Cameras, *, cfg: QueryConfig
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """RGB renders and field id maps of ``cams`` (as sized), one batched call per distinct size."""
        from realm.render import render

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
            lab = self.field.pixel_ids(out.features, out.alpha[..., 0], min_alpha=cfg.min_alpha)
            rgb = (out.colors.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
            lab_np = lab.cpu().numpy().astype(np.int32)
            for j, i in enumerate(idx):
                images[i], ids[i] = rgb[j], lab_np[j]
        return images, ids

    def prepare(self, cfg: QueryConfig | None = None, *, closeups: bool = False) -> RenderedViews:
        """Render, once per field, every training view a query of ``cfg`` can ask (kept in
        :attr:`views`): the candidate views at the camera resolution (the global stage) and, with the
        local stage on, at ``local_scale`` (the local stage asks the candidates that see the target);
        a query then renders only its close-ups. ``closeups``: also the close-ups of every field id
        (``n_closeups`` per id, placed as the local stage places them; the verification close-ups of an
        id are the same cameras), so that a query renders nothing. Returns the candidate views."""
        cfg = cfg or self.cfg
        cand = self.candidate_views(cfg)
        if not cfg.use_local:
            return cand
        self.render_local_scale([self.cameras[cand.source]], list(cand.source), cfg)
        if closeups:
            from realm.agent._single import local_sources

            cams = []
            for t in (int(t) for t in torch.unique(self.labels).tolist() if t > 0):
                src = local_sources(cand, t, cfg)
                close = self.closeups_around(self.coarse(t, cfg), src, cfg.n_closeups, cfg)
                if close is not None:
                    cams.append(close)
            self.render_local_scale(cams, [], cfg)
        return cand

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
        timer = timer or StageTimer(self.clock)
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
        close), coarse mask, local stage and refinement (:func:`realm.agent._single.answer`). ``cfg``
        (default: the engine's) applies to this call only; ``on_stage`` is told each stage's name."""
        from realm.agent._single import answer

        q = QueryRun(
            query, cfg or self.cfg, grounder, segmenter, on_stage or no_stage, StageTimer(self.clock)
        )
        _ = self.labels  # cached before a preparation thread may read it
        t_all = self.clock()
        with q.acc.activate(), StagePrep(enabled=q.cfg.prepare_next, clock=self.clock) as q.prep:
            result = answer(self, q)
        for k, v in q.prep.seconds.items():  # the preparation thread's seconds (not in 'ours_total')
            q.timer.book(k, v)
        q.timer.finish(self.clock() - t_all)
        result.accounting = q.acc.summary()
        return result

    # ------------------------------------------------------------------ shared by the rounds
    def view_order(self, cfg: QueryConfig, cand: RenderedViews) -> list[int]:
        """The candidate positions in the order views are asked: by distinct ids shown
        (``QueryConfig.topk_ids``), else in cluster order."""
        if cfg.topk_ids:
            return top_by_distinct_ids(cand.id_maps, len(cand.images), min_pixels=cfg.min_id_pixels)
        return list(range(len(cand.images)))

    def fallback_positions(self, cfg: QueryConfig, cand: RenderedViews, asked: list[int]) -> list[int]:
        """The next ``fallback_views`` candidates in :meth:`view_order`, skipping ``asked``."""
        skip = set(asked)
        return [p for p in self.view_order(cfg, cand) if p not in skip][: cfg.fallback_views]

    @staticmethod
    def jobs(rv: RenderedViews, contexts: list[ViewContext | None], stage: str = "") -> list[ViewJob]:
        """One job per rendered view (``stage``: the accounting stage its calls are booked to)."""
        return [
            ViewJob(rv.cameras.names[i], rv.images[i], rv.id_maps[i], contexts[i], stage)
            for i in range(len(rv.images))
        ]

    def ask(
        self, q: QueryRun, stage: Stage, key: str, *, ids_key: str, tail: TailRule | None
    ) -> RoundOutcome:
        """One round of ``stage`` (:func:`realm.agent._round.run_round`: each reply goes on to SAM and
        the id intersection as it arrives). Booked as 'sam_{key}' (segmenter), ``ids_key``
        (intersection) and 'mllm_{key}' (the rest of the round's wall time: waiting for replies not
        hidden by SAM)."""
        cfg = q.cfg
        q.stage(f"{key} grounding (MLLM)")
        oracle0 = q.timer.seconds.get(ORACLE_KEY, 0.0)  # speculative views' ground truth, inside the round
        limits = RoundLimits(cfg.concurrency, cfg.call_timeout_s, cfg.round_deadline_s, tail)
        rnd = run_round(q.grounder, q.segmenter, q.text, stage, limits)
        inner = q.timer.seconds.get(ORACLE_KEY, 0.0) - oracle0
        q.timer.book(f"mllm_{key}", max(0.0, rnd.wall_s - rnd.sam_s - rnd.ids_s - inner))
        q.timer.book(f"sam_{key}", rnd.sam_s)
        q.timer.book(ids_key, rnd.ids_s)
        return rnd

    @staticmethod
    def tail_rule(cfg: QueryConfig, *, global_round: bool = False) -> TailRule | None:
        """The slow-tail rule of the local and verification rounds (``QueryConfig.drop_tail``) and, with
        ``global_round``, of the global and fallback rounds (also ``drop_tail_global``); None: off."""
        on = cfg.drop_tail and (cfg.drop_tail_global or not global_round)
        return TailRule(cfg.tail_quorum, cfg.tail_grace) if on else None

    def render_local_scale(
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

    def closeups_around(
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

    def coarse(self, target: int, cfg: QueryConfig) -> np.ndarray:
        """(N,) bool coarse mask of field id ``target``: the Gaussians the field labels so."""
        return (self.labels == target).cpu().numpy()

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
            clock=self.clock,
        )
