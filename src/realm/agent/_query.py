"""Global-to-local spatial grounding: from a sentence to a refined 3D mask."""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from realm._util import resize_nearest
from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult, finish_lmseg, ground_views
from realm.agent._robust import spatial_core
from realm.agent._views import (
    closeup_cameras,
    estimate_up,
    kmeans_representatives,
    random_views,
    top_by_distinct_ids,
)
from realm.field import IdentityField
from realm.field._association import project_points
from realm.models._types import BoxSegmenter, Grounder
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


@dataclass
class QueryResult:
    """The outcome of one query."""

    query: str
    found: bool
    target_id: int | None
    mask3d: np.ndarray
    """(N,) bool refined per-Gaussian mask (all False when not found)."""
    coarse_mask3d: np.ndarray
    """(N,) bool mask from the classifier alone."""
    votes: dict[int, int]
    vote_scores: dict[int, float]
    global_answers: list[LMSegResult]
    local_answers: list[LMSegResult]
    global_views: list[str]
    local_views: list[str]
    timings: dict[str, float]
    """Seconds per stage; 'mllm_*' are grounder time, 'sam_*' segmenter time, 'ours_*' everything else."""
    config: dict[str, Any] = field(default_factory=dict)
    message: str = ""
    verify_answers: list[LMSegResult] = field(default_factory=list)
    """Answers of the verification close-ups (empty when the global vote was clear)."""

    def to_json(self) -> dict[str, Any]:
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
            "config": self.config,
        }


def _fit_max_side(cams: Cameras, max_side: int) -> Cameras:
    s = min(1.0, max_side / float(max(int(cams.width.max()), int(cams.height.max()))))
    return cams.scaled(s) if s < 1.0 else cams


class QueryEngine:
    """Runs queries on one scene and identity field; caches what does not depend on the query
    (candidate views, their renders and id maps, per-Gaussian labels), so later queries skip it."""

    def __init__(
        self,
        scene: GaussianScene,
        field_: IdentityField,
        cameras: Cameras,
        *,
        cfg: QueryConfig = QueryConfig(),
        backend: str = "auto",
        oracle: Any = None,
    ):
        field_.check_scene(scene)
        self.scene = scene
        self.field = field_.to(scene.device)
        self.cameras = cameras
        self.cfg = cfg
        self.backend = backend
        self.oracle = oracle
        """Ground-truth oracle, only for simulated models (evaluation)."""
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
        if self._labels is None:
            with torch.no_grad():
                self._labels = self.field.gaussian_labels()
        return self._labels

    @torch.no_grad()
    def render_views(self, cams: Cameras, source: list[int]) -> RenderedViews:
        from realm.render import render

        cams = _fit_max_side(cams, self.cfg.render_max_side)
        images, ids = [], []
        # one batched call per distinct size
        sizes: dict[tuple[int, int], list[int]] = {}
        for i in range(len(cams)):
            sizes.setdefault((int(cams.width[i]), int(cams.height[i])), []).append(i)
        images = [None] * len(cams)
        ids = [None] * len(cams)
        for idx in sizes.values():
            out = render(
                self.scene,
                cams[idx],
                features=self.field.features,
                rgb=True,
                depth="none",
                backend=self.backend,
            )
            lab = self.field.classify(out.features).argmax(-1) + 1
            lab[out.alpha[..., 0] < self.cfg.min_alpha] = 0
            rgb = (out.colors.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
            lab = lab.cpu().numpy().astype(np.int32)
            for j, i in enumerate(idx):
                images[i], ids[i] = rgb[j], lab[j]
        return RenderedViews(cams, images, ids, source)

    def candidate_views(self) -> RenderedViews:
        """The cluster representatives (or random views), rendered; cached per configuration."""
        cfg = self.cfg
        key = (cfg.view_sampling, cfg.n_cluster, cfg.direction_weight, cfg.render_max_side, cfg.seed)
        if key not in self._global:
            if cfg.view_sampling == "kmeans":
                idx = kmeans_representatives(
                    self.cameras, cfg.n_cluster, seed=cfg.seed, direction_weight=cfg.direction_weight
                )
            else:
                idx = random_views(len(self.cameras), cfg.n_cluster, seed=cfg.seed)
            self._global[key] = self.render_views(self.cameras[idx], idx)
        return self._global[key]

    def _sim_views(self, rv: RenderedViews, timings: dict[str, float] | None = None) -> list[Any]:
        """Ground truth of each rendered view, for simulated models only (timed as 'oracle_gt', which is
        evaluation overhead and not counted as realm's own time)."""
        if self.oracle is None:
            return [None] * len(rv.images)
        from realm.sim import SimView

        t0 = self._clock()
        try:
            return self._sim_views_inner(rv, SimView)
        finally:
            if timings is not None:
                timings["oracle_gt"] = timings.get("oracle_gt", 0.0) + self._clock() - t0

    def _sim_views_inner(self, rv: RenderedViews, SimView: Any) -> list[Any]:  # noqa: N803
        gt = (
            self.oracle.id_maps_sized(rv.cameras)
            if hasattr(self.oracle, "id_maps_sized")
            else self.oracle.id_maps(rv.cameras)
        )
        return [SimView(key=n, gt_ids=g) for n, g in zip(rv.cameras.names, gt, strict=True)]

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
        if cfg is not None and cfg != self.cfg:
            self.cfg = cfg
        cfg = self.cfg
        stage = on_stage or (lambda s: None)
        t: dict[str, float] = {}
        t_all = self._clock()
        n = self.scene.num_gaussians

        # ---------------- global stage
        stage("global views")
        t0 = self._clock()
        cand = self.candidate_views()
        if cfg.use_global:
            if cfg.topk_ids:
                pos = top_by_distinct_ids(cand.id_maps, cfg.n_global, min_pixels=cfg.min_id_pixels)
            else:
                pos = list(range(min(cfg.n_global, len(cand.images))))
        else:
            qseed = int(hashlib.sha256(f"{cfg.seed}:{query}".encode()).hexdigest()[:8], 16)
            pos = [int(np.random.default_rng(qseed).integers(len(cand.images)))]
        asked = cand.subset(pos)
        answers, t_ids = self._lmseg_views(query, asked, grounder, segmenter, t, "global", t0, stage)
        gcams = asked.cameras
        if not any(a.target_id is not None for a in answers) and cfg.use_global and cfg.fallback_views > 0:
            more = self._fallback_positions(cand, pos)
            if more:
                fb = cand.subset(more)
                extra, t_fb = self._lmseg_views(
                    query, fb, grounder, segmenter, t, "fallback", self._clock(), stage
                )
                answers, t_ids = answers + extra, t_ids + t_fb
                gcams = Cameras.concat([gcams, fb.cameras])
        t0 = self._clock()
        votes: Counter[int] = Counter()
        scores: dict[int, float] = {}
        for a in answers:
            if a.target_id is not None:
                votes[a.target_id] += 1
                scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score
        t["ours_vote"] = t_ids + self._clock() - t0
        empty = np.zeros(n, bool)
        if not votes:
            t["total"] = self._clock() - t_all
            self._finish_timings(t)
            return QueryResult(
                query,
                False,
                None,
                empty,
                empty,
                {},
                {},
                answers,
                [],
                list(gcams.names),
                [],
                t,
                asdict(cfg),
                message="not found: no global view grounded the query",
            )
        verify: list[LMSegResult] = []
        if self._undecided(votes):
            stage("verification close-ups (MLLM)")
            verify = self._verify(query, votes, scores, cand, grounder, segmenter, t)
        target = max(votes, key=lambda k: (votes[k], scores[k], -k))
        t0 = self._clock()
        coarse = self._spatial_core((self.labels == target).cpu().numpy())
        t["ours_coarse"] = self._clock() - t0

        def coarse_result(message: str = "") -> QueryResult:
            t["total"] = self._clock() - t_all
            self._finish_timings(t)
            return QueryResult(
                query,
                True,
                target,
                coarse.copy(),
                coarse,
                dict(votes),
                scores,
                answers,
                [],
                list(gcams.names),
                [],
                t,
                asdict(cfg),
                message=message,
                verify_answers=verify,
            )

        if not cfg.use_local or coarse.sum() == 0:
            return coarse_result()

        # ---------------- local stage
        stage("local views")
        t0 = self._clock()
        seen = [(int((m == target).sum()), i) for i, m in enumerate(cand.id_maps)]
        seen = [i for c, i in sorted(seen, reverse=True) if c >= cfg.min_id_pixels][: cfg.max_local_views]
        src_idx = [cand.source[i] for i in seen]
        lcams_list = [self.cameras[src_idx]] if src_idx else []
        close = self._closeups_around(coarse, src_idx, cfg.n_closeups)
        if close is not None:
            lcams_list.append(close)
        if not lcams_list:
            return coarse_result("no local view sees the target; coarse mask kept")
        lcams = Cameras.concat(lcams_list)
        if cfg.local_scale != 1.0:
            lcams = lcams.scaled(cfg.local_scale)
        local = self.render_views(lcams, src_idx + [-1] * (len(lcams) - len(src_idx)))
        lanswers, t_ids = self._lmseg_views(query, local, grounder, segmenter, t, "local", t0, stage)
        t0 = self._clock()
        keep = []
        for i, a in enumerate(lanswers):
            if a.mask is None:
                continue
            region = local.id_maps[i] == target
            inter = float((a.mask & region).sum())
            union = float((a.mask | region).sum()) or 1.0
            if a.target_id == target or inter / union >= cfg.min_local_iou:
                keep.append(i)
        t["ours_local_filter"] = t_ids + self._clock() - t0

        stage("refinement")
        t0 = self._clock()
        if keep:
            refined = self.refine(
                coarse,
                local.cameras[keep],
                [lanswers[i].mask for i in keep],
                [local.id_maps[i] == target for i in keep],
                timings=t,
                target_id=target,
            )
            refined = self._spatial_core(refined)
        else:
            refined = coarse.copy()
        t["ours_refine"] = self._clock() - t0
        t["total"] = self._clock() - t_all
        self._finish_timings(t)
        return QueryResult(
            query,
            True,
            target,
            refined,
            coarse,
            dict(votes),
            scores,
            answers,
            lanswers,
            list(gcams.names),
            [local.cameras.names[i] for i in keep],
            t,
            asdict(cfg),
            verify_answers=verify,
        )

    def _lmseg_views(
        self,
        query: str,
        rv: RenderedViews,
        grounder: Grounder,
        segmenter: BoxSegmenter,
        t: dict[str, float],
        key: str,
        t0: float,
        stage: Callable[[str], None] = lambda s: None,
    ) -> tuple[list[LMSegResult], float]:
        """LMSeg on the rendered views ``rv``: grounding in parallel, then the segmenter and the id
        intersection per view. Sets the timings ``ours_{key}_views`` (since ``t0``, ground-truth oracle
        excluded), ``mllm_{key}`` and ``sam_{key}``; returns the answers and the seconds of our own work
        after the grounder (the id intersections), which the caller books with its vote or filter."""
        before = t.get("oracle_gt", 0.0)
        sims = self._sim_views(rv, t)
        t[f"ours_{key}_views"] = self._clock() - t0 - (t.get("oracle_gt", 0.0) - before)
        stage(f"{key} grounding (MLLM)")
        groundings, wall = ground_views(
            grounder, rv.images, query, views=sims, concurrency=self.cfg.concurrency
        )
        t[f"mllm_{key}"] = wall
        stage(f"{key} masks")
        t1 = self._clock()
        answers = [
            finish_lmseg(
                rv.cameras.names[i], rv.images[i], rv.id_maps[i], groundings[i], segmenter, sim_view=sims[i]
            )
            for i in range(len(rv.images))
        ]
        t[f"sam_{key}"] = sum(a.timings.get("sam", 0.0) for a in answers)
        return answers, self._clock() - t1 - t[f"sam_{key}"]

    def _fallback_positions(self, cand: RenderedViews, asked: list[int]) -> list[int]:
        """Up to ``fallback_views`` candidate positions not in ``asked``, the next by distinct ids."""
        cfg = self.cfg
        if cfg.topk_ids:
            order = top_by_distinct_ids(cand.id_maps, len(cand.images), min_pixels=cfg.min_id_pixels)
        else:
            order = list(range(len(cand.images)))
        skip = set(asked)
        return [p for p in order if p not in skip][: cfg.fallback_views]

    def _closeups_around(self, mask3d: np.ndarray, source: list[int], n: int) -> Cameras | None:
        """``n`` close-ups (from the ``source`` training cameras) of the Gaussians in ``mask3d``: aimed at
        their median centre, sized by the 90th percentile of their distances to it."""
        means = self.scene.means[torch.as_tensor(mask3d, device=self.scene.device)].detach().cpu().numpy()
        if len(means) == 0:
            return None
        center = np.median(means, axis=0)
        extent = float(np.percentile(np.linalg.norm(means - center, axis=1), 90)) if len(means) > 1 else 0.05
        return closeup_cameras(
            self.cameras, source, center, max(extent, 1e-3), fill=self.cfg.closeup_fill, n=n, up=self._up
        )

    def _spatial_core(self, mask3d: np.ndarray) -> np.ndarray:
        """``mask3d`` without the Gaussians apart from its body (floaters; ``QueryConfig.spatial_core``)."""
        if not self.cfg.spatial_core:
            return mask3d
        return spatial_core(self.scene.means.detach().cpu().numpy(), mask3d)

    def _undecided(self, votes: Counter[int]) -> bool:
        """True when the global vote is too close to trust (see ``QueryConfig.verify_margin``)."""
        m = self.cfg.verify_margin
        if m <= 0 or not self.cfg.use_global or self.cfg.verify_views <= 0:
            return False
        ranked = sorted(votes.values(), reverse=True)
        return len(ranked) > 1 and ranked[0] - ranked[1] < m

    def _verify(
        self,
        query: str,
        votes: Counter[int],
        scores: dict[int, float],
        cand: RenderedViews,
        grounder: Grounder,
        segmenter: BoxSegmenter,
        t: dict[str, float],
    ) -> list[LMSegResult]:
        """Close-ups around each leading candidate id, asked again; their answers for those candidates
        add to ``votes`` and ``scores`` in place. A close-up of a wrong candidate shows the true target
        when it is nearby (and is answered 'not found' when it is not), one of the right candidate shows
        it large."""
        cfg = self.cfg
        t0 = self._clock()
        ranked = sorted(votes, key=lambda k: (votes[k], scores[k], -k), reverse=True)[: cfg.verify_candidates]
        cams = []
        for c in ranked:
            seen = sorted(((int((m == c).sum()), i) for i, m in enumerate(cand.id_maps)), reverse=True)
            src = [cand.source[i] for n_px, i in seen if n_px >= cfg.min_id_pixels] or [
                cand.source[seen[0][1]]
            ]
            close = self._closeups_around((self.labels == c).cpu().numpy(), src, cfg.verify_views)
            if close is not None:
                close.names = [f"verify_id{c}_{n}" for n in close.names]  # unique per render
                cams.append(close)
        if not cams:
            return []
        vc = Cameras.concat(cams)
        if cfg.local_scale != 1.0:
            vc = vc.scaled(cfg.local_scale)
        rv = self.render_views(vc, [-1] * len(vc))
        answers, t_ids = self._lmseg_views(query, rv, grounder, segmenter, t, "verify", t0)
        t0 = self._clock()
        # verification decides among the candidates: an id a close-up's mask names that no global view
        # voted for is more likely the field's reading of an unfamiliar viewpoint than a new target
        for a in answers:
            if a.target_id in ranked:
                votes[a.target_id] += 1
                scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score
        t["ours_verify_vote"] = t_ids + self._clock() - t0
        return answers

    @staticmethod
    def _finish_timings(t: dict[str, float]) -> None:
        mllm = sum(v for k, v in t.items() if k.startswith("mllm_"))
        sam = sum(v for k, v in t.items() if k.startswith("sam_"))
        t["mllm_total"] = mllm
        t["sam_total"] = sam
        t["ours_total"] = t["total"] - mllm - sam - t.get("oracle_gt", 0.0)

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
    ) -> np.ndarray:
        """Optimise per-Gaussian mask values so that their rendering matches the local 2D masks (L1).

        Views are cropped to a common window around the target (so that one batched render per step
        suffices and only Gaussians that can matter are rasterised); Gaussians that project into the
        windows take part; all others keep their coarse value, and so do those the identity field is sure
        about (``QueryConfig.refine_confidence``, given ``target_id``): a few noisy 2D masks then only
        decide what the field left ambiguous.
        """

        cfg = self.cfg
        dev = self.scene.device
        # rescale to the refinement resolution
        s = min(1.0, cfg.refine_max_side / float(max(int(cams.width.max()), int(cams.height.max()))))
        small = cams.scaled(s) if s < 1.0 else cams
        tm = [resize_nearest(m, int(small.width[i]), int(small.height[i])) for i, m in enumerate(masks)]
        tr = [resize_nearest(r, int(small.width[i]), int(small.height[i])) for i, r in enumerate(regions)]
        # common crop window around (mask | coarse region) of every view
        boxes = []
        for m, r in zip(tm, tr, strict=True):
            ys, xs = np.nonzero(m | r)
            if len(xs) == 0:
                boxes.append(None)
                continue
            boxes.append((xs.min(), ys.min(), xs.max() + 1, ys.max() + 1))
        valid = [i for i, b in enumerate(boxes) if b is not None]
        if not valid:
            return coarse.copy()
        mg = cfg.candidate_margin_px
        cw = min(int(small.width.min()), max(boxes[i][2] - boxes[i][0] for i in valid) + 2 * mg)
        ch = min(int(small.height.min()), max(boxes[i][3] - boxes[i][1] for i in valid) + 2 * mg)
        crops, targets = [], []
        for i in valid:
            x0, y0, x1, y1 = boxes[i]
            w, h = int(small.width[i]), int(small.height[i])
            ox = int(np.clip((x0 + x1) // 2 - cw // 2, 0, w - cw))
            oy = int(np.clip((y0 + y1) // 2 - ch // 2, 0, h - ch))
            c = small[i]
            crops.append(
                Cameras(
                    world_to_cam=c.world_to_cam,
                    fx=c.fx,
                    fy=c.fy,
                    cx=c.cx - ox,
                    cy=c.cy - oy,
                    width=np.array([cw]),
                    height=np.array([ch]),
                    names=c.names,
                )
            )
            targets.append(tm[i][oy : oy + ch, ox : ox + cw])
        crop_cams = Cameras.concat(crops)
        target = torch.as_tensor(np.stack(targets).astype(np.float32), device=dev)  # (C, ch, cw)

        # Gaussians that can matter: centre projects into a window (with margin)
        uv, z = project_points(self.scene.means.detach(), crop_cams)
        inside = (
            (uv[..., 0] >= -mg)
            & (uv[..., 0] < cw + mg)
            & (uv[..., 1] >= -mg)
            & (uv[..., 1] < ch + mg)
            & (z > 0)
        ).any(0)
        cand = torch.nonzero(inside).squeeze(1)
        if len(cand) == 0 or cfg.steps <= 0:  # nothing to optimise: skip the weights/renders
            return coarse.copy()
        sub = self.scene.subset(cand)
        base = torch.as_tensor(coarse, device=dev)[cand].float()
        logit = ((base * 2 - 1) * cfg.init_logit).clone().requires_grad_(True)
        opt = torch.optim.Adam([logit], lr=cfg.refine_lr)
        # geometry is frozen: the crops' sparse blend weights are computed once (by the reference
        # rasteriser on the CPU, from gsplat's per-pixel lists on CUDA); a step is one sparse product
        from realm.render._frozen import FrozenRaster

        fr = FrozenRaster.build(sub, crop_cams, backend=self.backend, mode="weights")
        # only Gaussians that visibly contribute take part: Adam would move near-invisible ones
        # (tiny, noisy gradients) as far as visible ones
        frozen = fr.weight_mass() < cfg.min_refine_weight
        if cfg.refine_confidence < 1.0 and target_id is not None:
            with torch.no_grad():
                prob = self.field.classify(self.field.features[cand]).softmax(-1)[:, target_id - 1]
            frozen |= (prob >= cfg.refine_confidence) | (prob <= 1.0 - cfg.refine_confidence)
        frozen_idx = torch.nonzero(frozen).squeeze(1)  # once: boolean indexing syncs every step
        t_steps = self._clock()

        def forward() -> torch.Tensor:
            return fr.render(torch.sigmoid(logit)[:, None])[..., 0]

        # L1 to the local 2D masks; background pixels in a band of refine_ignore_px around each mask
        # do not count: a mask a pixel too tight (as SAM's and the simulated segmenter's can be) would
        # otherwise switch off the object's edge Gaussians, while a mask a pixel too wide cannot switch
        # on the confidently-background Gaussians there (they are frozen), so errors would only erode
        care = torch.ones_like(target)
        if cfg.refine_ignore_px > 0:
            r_px = cfg.refine_ignore_px
            grown = torch.nn.functional.max_pool2d(target[:, None], 2 * r_px + 1, 1, r_px)[:, 0]
            care = 1.0 - (grown - target)  # (C, ch, cw): 0 on the band, 1 elsewhere
        norm = care.sum().clamp_min(1.0)
        for _ in range(cfg.steps):
            loss = (care * (forward() - target).abs()).sum() / norm
            opt.zero_grad(set_to_none=True)
            loss.backward()
            logit.grad.index_fill_(0, frozen_idx, 0.0)
            opt.step()
        if timings is not None:  # the optimisation loop alone (the rest of ours_refine is set-up)
            timings["refine_steps_only"] = self._clock() - t_steps
        refined = coarse.copy()
        keep = ~frozen
        refined[cand[keep].cpu().numpy()] = (
            (torch.sigmoid(logit[keep]) > cfg.threshold).detach().cpu().numpy()
        )
        return refined
