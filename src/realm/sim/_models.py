"""Simulated 2D models (grounder, box segmenter) that read the ground truth of synthetic scenes.

These are EVALUATION TOOLS, not models: they look at the ground-truth instance-id map of the exact view
they are asked about (passed as ``context=``, a :class:`realm.models.ViewContext`) and make errors under a documented, seeded error
model (docs/SIMULATED_MODELS.md), so the 3D pipeline can be measured without any weights. Every answer
is a pure function of ``(seed, view key, query)`` (grounder) or ``(seed, image key, box)`` (segmenter):
the same inputs give the same answer regardless of call order or threads.

Boxes are XYXY in pixels of the view (continuous coordinates: pixel i covers [i, i+1)).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy import ndimage

from realm._util import bounded, check_bounds
from realm.errors import ConfigError, ModelError
from realm.models import BoxMask, BoxXYXY, Grounding, MultiGrounding, ViewContext, box_iou_xyxy, spec_options
from realm.sim._masks import disc, seeded_rng

NEEDS_GT_ERROR = "simulated model needs ground truth"
"""``Grounding.error`` of a simulated grounder called without ``context=``."""
FRAME = "pixels"
"""Box frame of the simulated grounder's raw replies (integer pixels of the view, as sent)."""


SimView = ViewContext
"""The ground-truth context simulated models read (:class:`realm.models.ViewContext`)."""


def normalize_query(text: str) -> str:
    """Case- and whitespace-insensitive form of a prompt text (lower case, single spaces, stripped)."""
    return " ".join(str(text).lower().split())


def _check_image(image: np.ndarray | None, gt: np.ndarray, key: str) -> None:
    if image is None:
        return
    if tuple(np.shape(image)[:2]) != tuple(gt.shape):
        raise ConfigError(
            f"SimView {key!r}: ground truth is {gt.shape[1]}x{gt.shape[0]} (WxH) but the image is "
            f"{np.shape(image)[1]}x{np.shape(image)[0]}"
        )


def _rate(name: str, v: float) -> None:
    if not 0.0 <= float(v) <= 1.0:
        raise ConfigError(f"{name}={v!r}: must be a probability in [0, 1]")


# --------------------------------------------------------------------------------------------- grounder


@dataclass(frozen=True)
class SimGrounderConfig:
    """Error model of :class:`SimulatedGrounder` (besides the wrong-answer probability ``p``)."""

    base_weight: float = bounded(1.0, ge=0.0)
    """Weight every visible distractor gets when a wrong answer is drawn."""
    same_category_weight: float = bounded(4.0, ge=0.0)
    """Extra weight of a distractor with the target's category (look-alikes are confused most)."""
    neighbour_weight: float = bounded(2.0, ge=0.0)
    """Extra weight of a spatial neighbour: ``neighbour_weight * exp(-d / (neighbour_scale * diag))``,
    d = distance between the pixel centroids of target and distractor, diag = image diagonal."""
    neighbour_scale: float = bounded(0.15, gt=0.0)
    """Length scale of the neighbour weight, as a fraction of the image diagonal."""
    distractor_kinds: tuple[str, ...] = ("object", "furniture")
    """Instance kinds a wrong answer can pick (rooms -- walls, floor -- are never answered)."""
    min_visible_px: int = bounded(40, ge=1)
    """A target with fewer visible pixels than this is "barely visible": the answer is not-found."""
    min_visible_share: float = bounded(0.001, ge=0.0, le=1.0)
    """... or with a smaller share of the image area than this (the larger threshold applies).
    The same threshold decides which distractors are visible enough to be answered."""
    jitter_frac: float = bounded(0.03, ge=0.0)
    """Std of the offset of each box edge, as a fraction of the box width (x edges) or height (y edges)."""
    jitter_max_sigmas: float = bounded(2.0, ge=0.0)
    """Edge offsets are truncated at this many standard deviations."""
    malformed_rate: float = bounded(0.03, ge=0.0, le=1.0)
    """Probability that the raw reply is malformed (truncated JSON or prose without a box)."""
    absent_answer_rate: float = bounded(0.0, ge=0.0, le=1.0)
    """Probability of boxing a distractor anyway when the target is not (or barely) visible; for a
    multi-target query, when none of its targets is, which includes every query for an object absent
    from the scene (e.g. 0.1: one absent query in ten still gets a box)."""

    def __post_init__(self) -> None:
        check_bounds(self)


def _as_row(item: Any) -> dict[str, Any]:
    """An instance-table row as a dict, from a mapping or a dataclass record (``realm.sim._gt.Instance``)."""
    if isinstance(item, Mapping):
        return dict(item)
    if dataclasses.is_dataclass(item) and not isinstance(item, type):
        return dataclasses.asdict(item)
    raise ConfigError(f"instance table row {item!r}: expected a dict or a dataclass record")


def _fmt_p(p: float) -> str:
    return f"{float(p):g}"


def instance_bbox(gt_ids: np.ndarray, inst_id: int) -> BoxXYXY | None:
    """Tight XYXY pixel box of the pixels of ``inst_id`` in ``gt_ids`` (H, W), or None if absent."""
    ys, xs = np.nonzero(gt_ids == inst_id)
    if ys.size == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def format_reply(
    *, found: bool, box_xyxy: Sequence[int] | None, label: str, category: str, explanation: str
) -> str:
    """The reply the real grounding prompt asks for (:mod:`realm.models._prompt`), in the "pixels" frame.

    ``{"found": true, "bbox_2d": [x1, y1, x2, y2], "label": ..., "category": ..., "explanation": ...}``
    with integer pixels, or ``{"found": false, "bbox_2d": null, "label": "", "category": "", ...}``.
    """
    from realm.models import box_key

    box = [int(v) for v in box_xyxy] if (found and box_xyxy is not None) else None
    obj: dict[str, Any] = {
        "found": bool(found and box is not None),
        box_key(FRAME): box,
        "label": label if box is not None else "",
        "category": category if box is not None else "",
        "explanation": explanation,
    }
    return json.dumps(obj)


@dataclass(frozen=True)
class _Visibility:
    """Pixel areas of one view's ids and which are visible enough to be answered."""

    flat: np.ndarray
    """(H*W,) int64 ids (negative ids as 0)"""
    area: np.ndarray
    """(n,) float64 pixels per id"""
    visible: np.ndarray
    """(n,) bool; id 0 never"""
    n: int
    W: int
    H: int


def format_multi_reply(items: Sequence[tuple[Sequence[int], str, str, str]], explanation: str) -> str:
    """The reply the multi-target prompt asks for (``realm.models._prompt.multi_grounding_system_prompt``),
    frame "pixels": ``{"objects": [{"bbox_2d": [x1, y1, x2, y2], "label", "category", "explanation"}, ...],
    "explanation": ...}``; items are (integer box, label, category, explanation)."""
    from realm.models import box_key

    objects = [
        {box_key(FRAME): [int(v) for v in box], "label": label, "category": category, "explanation": why}
        for box, label, category, why in items
    ]
    return json.dumps({"objects": objects, "explanation": explanation})


def _malform(text: str, *, kind_u: float, cut_u: float) -> tuple[str, str]:
    """A malformed version of ``text``: truncated before its box is complete, or prose without a box.

    Returns (text, kind) with kind "truncated" or "prose".
    """
    if kind_u < 0.5:
        stop = text.find("]")
        stop = len(text) - 1 if stop < 0 else stop  # never include the box's closing bracket / final brace
        return text[: 1 + int(cut_u * max(stop - 1, 0))], "truncated"
    return (
        "Sure! I looked carefully and I think the object you mean is in the picture, near the middle.",
        "prose",
    )


class SimulatedGrounder:
    """A SIMULATED grounder: answers from the view's ground truth with seeded, documented errors.

    instances: the scene's instance table: dicts (or dataclass records such as ``realm.sim._gt.Instance``)
    with at least ``id``, ``name``, ``category``, ``kind``.
    prompts: object name -> {"explicit": [texts], "implicit": [texts]}; a query is resolved to its
    object by exact, case/space-insensitive match of any of these texts (instance names of objects with
    prompts are accepted too when unambiguous).
    p: probability of answering a DIFFERENT visible object when the target is visible.
    """

    simulated = True
    """An evaluation tool reading ground truth."""

    def __init__(
        self,
        instances: Sequence[Mapping[str, Any] | Any],
        prompts: Mapping[str, Mapping[str, Sequence[str]]],
        *,
        p: float = 0.3,
        seed: int = 0,
        cfg: SimGrounderConfig = SimGrounderConfig(),
        set_queries: Sequence[Mapping[str, Any]] = (),
    ):
        _rate("p", p)
        self.p = float(p)
        self.seed = int(seed)
        self.cfg = cfg
        self.name = f"simulated-grounder(p={_fmt_p(self.p)},seed={self.seed})"
        self._inst: dict[int, dict[str, Any]] = {}
        for item in instances:
            row = _as_row(item)
            try:
                iid = int(row["id"])
            except (KeyError, TypeError, ValueError) as e:
                raise ConfigError(f"instance table row {row!r}: needs an integer 'id'") from e
            if iid <= 0 or iid in self._inst:
                raise ConfigError(f"instance table: id {iid} is not positive or appears twice")
            self._inst[iid] = row
        by_name: dict[str, list[int]] = {}
        for iid, row in self._inst.items():
            by_name.setdefault(str(row.get("name", "")), []).append(iid)
        self._query: dict[str, int] = {}
        for obj_name, texts in prompts.items():
            ids = by_name.get(str(obj_name), [])
            if len(ids) != 1:
                raise ConfigError(
                    f"prompt table: object {obj_name!r} matches {len(ids)} instances of the table (need 1)"
                )
            if not isinstance(texts, Mapping):
                raise ConfigError(
                    f"prompt table: {obj_name!r} must map to {{'explicit': [...], 'implicit': [...]}}"
                )
            groups = [[g] if isinstance(g, str) else list(g) for g in texts.values()]
            for text in [t for group in groups for t in group]:
                q = normalize_query(text)
                if not q:
                    continue
                if self._query.get(q, ids[0]) != ids[0]:
                    other = self._inst[self._query[q]]["name"]
                    raise ConfigError(
                        f"prompt table: {text!r} is a prompt of both {obj_name!r} and {other!r}"
                    )
                self._query[q] = ids[0]
        for obj_name in prompts:  # names as aliases, only where they do not clash with a prompt
            self._query.setdefault(normalize_query(obj_name), by_name[str(obj_name)][0])
        self._sets: dict[str, tuple[int, ...]] = {}
        for rec in set_queries:
            set_text, names = rec.get("text"), rec.get("targets")
            if (
                not isinstance(set_text, str)
                or not normalize_query(set_text)
                or not isinstance(names, list | tuple)
            ):
                raise ConfigError(f"set query {rec!r}: needs a 'text' and a 'targets' list of object names")
            ids = []
            for name in names:
                hits = by_name.get(str(name), [])
                if len(hits) != 1:
                    raise ConfigError(
                        f"set query {set_text!r}: target {name!r} matches {len(hits)} instances"
                    )
                ids.append(hits[0])
            q, key = normalize_query(set_text), tuple(sorted(set(ids)))
            if self._sets.get(q, key) != key or (q in self._query and key != (self._query[q],)):
                raise ConfigError(f"set query {set_text!r}: the set_text already means other objects")
            self._sets[q] = key

    # -- queries

    def target_of(self, query: str) -> dict[str, Any] | None:
        """The instance-table row ``query`` resolves to, or None when it is not in the prompt table."""
        iid = self._query.get(normalize_query(query))
        return None if iid is None else dict(self._inst[iid])

    def targets_of(self, query: str) -> list[dict[str, Any]] | None:
        """The instance-table rows a query means (set queries first, then single-object prompts), by id;
        ``[]`` for a query about an absent object; None when the query is in neither table."""
        q = normalize_query(query)
        ids = self._sets.get(q, (self._query[q],) if q in self._query else None)
        return None if ids is None else [dict(self._inst[i]) for i in ids]

    def _not_found(self, raw: str, error: str, t0: float, **extra: Any) -> Grounding:
        return Grounding(
            found=False,
            box_xyxy=None,
            raw_text=raw,
            error=error,
            latency_s=time.perf_counter() - t0,
            extra={"simulated": True, "model": self.name, **extra},
        )

    def ground(
        self, image: np.ndarray | None, query: str, *, context: ViewContext | None = None
    ) -> Grounding:
        """Box the object ``query`` means in the view ``context`` describes (image is only checked for
        size; pixels are unused).

        Never raises for model-like failures; raises :class:`ConfigError` if ``image`` and ``context``
        disagree in size.
        """
        t0 = time.perf_counter()
        view = context
        if view is None:
            return self._not_found("", NEEDS_GT_ERROR, t0, sim_outcome="no_view")
        gt = view.gt_ids
        _check_image(image, gt, view.key)
        q = normalize_query(query)
        target = self._query.get(q)
        if target is None:
            return self._not_found(
                "",
                f"query {query!r} is not in the simulation's prompt table",
                t0,
                sim_outcome="unknown_query",
                sim_view=view.key,
            )
        cfg = self.cfg
        H, W = gt.shape
        g = seeded_rng(self.seed, "grounder", view.key, q)
        # Every draw is made on every call, in this order, so that changing one rate does not move others.
        u_malformed, u_wrong, u_pick, u_absent, u_mal_kind, u_mal_cut = g.random(6)
        z = np.clip(g.standard_normal(4), -cfg.jitter_max_sigmas, cfg.jitter_max_sigmas)

        vis = self._visibility(gt, (target,))
        area, visible = vis.area, vis.visible
        t_row = self._inst[target]
        t_visible = bool(visible[target])

        # Distractors: visible instances of the allowed kinds, other than the target.
        cand = self._distractors(visible, (target,))
        chosen: int | None = None
        outcome: str
        if t_visible:
            if cand and u_wrong < self.p:
                outcome = "wrong"
            else:
                chosen, outcome = target, "correct"
        else:
            outcome = "hallucinated" if (cand and u_absent < cfg.absent_answer_rate) else "not_visible"
        if outcome in ("wrong", "hallucinated"):
            chosen = self._draw_distractor(
                cand, t_row.get("category"), u_pick, vis, target if t_visible else None
            )

        box_int: list[int] | None = None
        if chosen is not None:
            c_row = self._inst[chosen]
            box_int = self._jittered_box(gt, chosen, z)
            label, category, explanation = self._describe(c_row)
            raw = format_reply(
                found=True, box_xyxy=box_int, label=label, category=category, explanation=explanation
            )
        else:
            label = ""
            why = "is not visible" if area[target] == 0 else "is barely visible"
            explanation = f"No object matching the request is clearly visible (the target {why})."
            raw = format_reply(found=False, box_xyxy=None, label="", category="", explanation=explanation)

        malformed: str | None = None
        if u_malformed < cfg.malformed_rate:
            raw, malformed = _malform(raw, kind_u=u_mal_kind, cut_u=u_mal_cut)

        from realm.models import parse_grounding

        parsed = parse_grounding(raw, frame=FRAME, orig_wh=(W, H), input_wh=(W, H))
        extra = {
            **parsed.extra,
            "simulated": True,
            "model": self.name,
            "sim_outcome": outcome,
            "sim_malformed": malformed,
            "sim_view": view.key,
            "sim_target_id": target,
            "sim_answer_id": chosen,
            "sim_target_visible_px": int(area[target]),
        }
        return dataclasses.replace(parsed, raw_text=raw, latency_s=time.perf_counter() - t0, extra=extra)

    async def aground(
        self, image: np.ndarray | None, query: str, *, context: ViewContext | None = None
    ) -> Grounding:
        """Async :meth:`ground` (computes inline: it is cheap and never waits on I/O)."""
        return self.ground(image, query, context=context)

    # -- several targets

    def ground_multi(
        self, image: np.ndarray | None, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Box EVERY object ``query`` means in the view ``context`` describes (zero, one or several; docs/SIMULATED_MODELS.md).

        Each target gets the single-object error model on its own: visible, it is boxed, or with
        probability ``p`` a distractor (never another target) is boxed in its place; not visible, it
        is left out. With no target visible (an absent object, or all targets hidden in this view) the
        answer is empty ("absent") except with probability ``absent_answer_rate`` one distractor. For
        a query with one target the boxes are exactly those of :meth:`ground`.
        """
        t0 = time.perf_counter()
        base = {"simulated": True, "model": self.name}
        view = context
        if view is None:
            return MultiGrounding((), error=NEEDS_GT_ERROR, extra={**base, "sim_outcome": "no_view"})
        gt = view.gt_ids
        _check_image(image, gt, view.key)
        q = normalize_query(query)
        targets = self._sets.get(q, (self._query[q],) if q in self._query else None)
        if targets is None:
            error = f"query {query!r} is not in the simulation's prompt or set-query tables"
            return MultiGrounding((), error=error, extra={**base, "sim_outcome": "unknown_query"})
        cfg = self.cfg
        H, W = gt.shape
        g = seeded_rng(self.seed, "grounder", view.key, q)
        u_malformed, u_wrong, u_pick, u_absent, u_mal_kind, u_mal_cut = g.random(6)
        z = np.clip(g.standard_normal(4), -cfg.jitter_max_sigmas, cfg.jitter_max_sigmas)
        vis = self._visibility(gt, targets)
        cand = self._distractors(vis.visible, targets)
        outcomes: dict[int, str] = {}
        answers: list[tuple[int, np.ndarray]] = []  # (GT id boxed, its edge offsets z)
        for t in targets:
            if not vis.visible[t]:
                outcomes[t] = "not_visible"
                continue
            if len(targets) == 1:  # the single-object draws
                uw, up, zt = u_wrong, u_pick, z
            else:
                t_rng = seeded_rng(self.seed, "grounder", view.key, q, f"target={self._inst[t].get('name')}")
                _, uw, up, *_ = t_rng.random(6)
                zt = np.clip(t_rng.standard_normal(4), -cfg.jitter_max_sigmas, cfg.jitter_max_sigmas)
            if cand and uw < self.p:
                outcomes[t] = "wrong"
                answers.append((self._draw_distractor(cand, self._inst[t].get("category"), up, vis, t), zt))
            else:
                outcomes[t] = "correct"
                answers.append((t, zt))
        hallucinated = not answers and bool(cand) and u_absent < cfg.absent_answer_rate
        if hallucinated:
            category = self._inst[targets[0]].get("category") if targets else None
            answers.append((self._draw_distractor(cand, category, u_pick, vis, None), z))
        items, answered = [], []
        for chosen, zc in answers:
            if chosen in answered:  # two targets confused with one distractor: boxed once
                continue
            answered.append(chosen)
            label, category, explanation = self._describe(self._inst[chosen])
            items.append((self._jittered_box(gt, chosen, zc), label, category, explanation))
        why = "No object matching the request is clearly visible."
        raw = format_multi_reply(items, f"{len(items)} object(s) match the request." if items else why)
        malformed: str | None = None
        if u_malformed < cfg.malformed_rate:
            raw, malformed = _malform(raw, kind_u=u_mal_kind, cut_u=u_mal_cut)

        from realm.models import parse_multi_grounding

        parsed = parse_multi_grounding(raw, frame=FRAME, orig_wh=(W, H), input_wh=(W, H))
        extra = {
            **parsed.extra,
            **base,
            "sim_outcome": "hallucinated" if hallucinated else ("answered" if answers else "none_visible"),
            "sim_target_outcomes": {int(t): o for t, o in outcomes.items()},
            "sim_malformed": malformed,
            "sim_view": view.key,
            "sim_target_ids": [int(t) for t in targets],
            "sim_answer_ids": [int(a) for a in answered],
            "sim_target_visible_px": {int(t): int(vis.area[t]) for t in targets},
        }
        return dataclasses.replace(parsed, raw_text=raw, latency_s=time.perf_counter() - t0, extra=extra)

    async def aground_multi(
        self, image: np.ndarray | None, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Async :meth:`ground_multi` (computes inline)."""
        return self.ground_multi(image, query, context=context)

    # -- the error model's pieces (shared by both paths, draw for draw)

    def _visibility(self, gt: np.ndarray, targets: Sequence[int]) -> _Visibility:
        cfg = self.cfg
        H, W = gt.shape
        flat = gt.ravel().astype(np.int64)
        flat = np.where(flat > 0, flat, 0)
        n = max(int(flat.max(initial=0)), *targets, 0) + 1
        area = np.bincount(flat, minlength=n).astype(np.float64)
        thr = max(float(cfg.min_visible_px), cfg.min_visible_share * H * W)
        visible = area >= thr
        visible[0] = False
        return _Visibility(flat, area, visible, n, W, H)

    def _distractors(self, visible: np.ndarray, targets: Sequence[int]) -> list[int]:
        """Visible instances of the allowed kinds, other than the targets."""
        kinds = self.cfg.distractor_kinds
        return [
            i
            for i in np.flatnonzero(visible).tolist()
            if i not in targets and i in self._inst and self._inst[i].get("kind", "object") in kinds
        ]

    def _draw_distractor(
        self, cand: list[int], category: Any, u_pick: float, vis: _Visibility, near: int | None
    ) -> int:
        """One distractor, drawn by weight (look-alikes of ``category``, neighbours of visible ``near``)."""
        cfg = self.cfg
        w = np.full(len(cand), cfg.base_weight)
        same = np.array([self._inst[i].get("category") == category for i in cand])
        w += cfg.same_category_weight * same
        if near is not None:  # pixel centroids (pixel centres at +0.5)
            flat, area, n, W, H = vis.flat, vis.area, vis.n, vis.W, vis.H
            yy, xx = np.divmod(np.arange(flat.size), W)
            cx = np.bincount(flat, weights=xx + 0.5, minlength=n) / np.maximum(area, 1)
            cy = np.bincount(flat, weights=yy + 0.5, minlength=n) / np.maximum(area, 1)
            diag = float(np.hypot(H, W))
            d = np.hypot(cx[cand] - cx[near], cy[cand] - cy[near])
            w += cfg.neighbour_weight * np.exp(-d / (cfg.neighbour_scale * diag))
        if w.sum() <= 0:
            w = np.ones(len(cand))
        cdf = np.cumsum(w) / w.sum()
        return cand[min(int(np.searchsorted(cdf, u_pick, side="right")), len(cand) - 1)]

    def _jittered_box(self, gt: np.ndarray, chosen: int, z: np.ndarray) -> list[int]:
        """The chosen instance's tight box, each edge moved by ``z`` * jitter, in integer pixels."""
        H, W = gt.shape
        b = instance_bbox(gt, chosen)
        assert b is not None
        bw, bh = b[2] - b[0], b[3] - b[1]
        scale = np.array([bw, bh, bw, bh]) * self.cfg.jitter_frac
        jb = np.array(b) + z * scale
        x0, x1 = np.clip(np.round(jb[[0, 2]]), 0, W)
        y0, y1 = np.clip(np.round(jb[[1, 3]]), 0, H)
        x0, x1 = min(x0, W - 1), max(x1, min(x0, W - 1) + 1)
        y0, y1 = min(y0, H - 1), max(y1, min(y0, H - 1) + 1)
        return [int(x0), int(y0), int(x1), int(y1)]

    @staticmethod
    def _describe(row: Mapping[str, Any]) -> tuple[str, str, str]:
        label, category = str(row.get("name", "")), str(row.get("category", ""))
        return label, category, f"The {label} is the {category} that best matches the request."

    def __repr__(self) -> str:
        return f"SimulatedGrounder({self.name}, {len(self._inst)} instances, {len(self._query)} prompts)"


# -------------------------------------------------------------------------------------------- segmenter


@dataclass(frozen=True)
class SimSegmenterConfig:
    """Error model of :class:`SimulatedSegmenter`."""

    pick: Literal["bbox", "iou", "majority"] = "bbox"
    """Which GT instance a box means: "bbox" = the instance whose visible bounding box has the highest
    IoU with the box (a box drawn around a partly hidden object means that object, not the occluder
    covering most of the box; ties go to more pixels inside); "iou" = the instance whose whole mask in
    the view has the highest IoU with the box rectangle; "majority" = the instance with the most pixels
    inside the box."""
    max_boundary_px: int = bounded(2, ge=0)
    """The mask is eroded/dilated by a uniform random integer radius in [-r, r] pixels per call, with
    r = min(max_boundary_px, round(max_boundary_frac * sqrt(clean mask area)))."""
    max_boundary_frac: float = bounded(0.1, ge=0.0)
    """Caps the radius for small masks (a 10x10 px object gets at most 1 px, 20x20 and larger 2 px)."""
    leak_rate: float = bounded(0.05, ge=0.0, le=1.0)
    """Probability that the mask leaks into a touching instance (adds its pixels inside the box)."""

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.pick not in ("bbox", "iou", "majority"):
            raise ConfigError(f"SimSegmenterConfig.pick={self.pick!r}: must be 'bbox', 'iou' or 'majority'")


def _best_bbox_instance(gt: np.ndarray, box: tuple[int, int, int, int], inside: np.ndarray) -> int:
    """Among the instances with pixels inside the integer XYXY ``box``, the one whose visible bounding
    box has the highest IoU with it (ties: more pixels inside)."""
    slices = ndimage.find_objects(np.where(gt > 0, gt, 0).astype(np.int64))  # one pass for every id
    best, best_key = 0, (-1.0, -1)
    for k in np.flatnonzero(inside).tolist():
        sy, sx = slices[k - 1]
        x0, y0, x1, y1 = (float(v) for v in box)
        fit = box_iou_xyxy((x0, y0, x1, y1), (sx.start, sy.start, sx.stop, sy.stop))
        if (fit, int(inside[k])) > best_key:
            best, best_key = int(k), (fit, int(inside[k]))
    return best


class SimulatedSegmenter:
    """A SIMULATED box segmenter (SAM stand-in) that reads the view's ground truth.

    The mask is the picked GT instance (see :attr:`SimSegmenterConfig.pick`) restricted to the box,
    possibly leaked into a touching instance, with boundary noise; the score is the IoU of the returned
    mask with the clean one (a perfectly calibrated "predicted IoU"). ``BoxMask`` has no error field, so
    calling without ``context=`` raises :class:`ModelError`.
    """

    simulated = True
    """An evaluation tool reading ground truth."""

    def __init__(self, *, seed: int = 0, cfg: SimSegmenterConfig = SimSegmenterConfig()):
        self.seed = int(seed)
        self.cfg = cfg
        self.name = f"simulated-segmenter(seed={self.seed})"

    def segment(
        self,
        image: np.ndarray | None,
        box_xyxy: BoxXYXY,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> BoxMask:
        """(H, W) bool mask for the XYXY pixel box; deterministic in (seed, image_key or context.key, box)."""
        t0 = time.perf_counter()
        view = context
        if view is None:
            raise ModelError(f"{self.name}: {NEEDS_GT_ERROR} (pass context=ViewContext(key, gt_ids))")
        gt = view.gt_ids
        _check_image(image, gt, view.key)
        H, W = gt.shape
        cfg = self.cfg
        key = image_key if image_key is not None else view.key
        box = tuple(float(v) for v in box_xyxy)
        if len(box) != 4:
            raise ConfigError(f"box {box_xyxy!r}: expected 4 numbers (x0, y0, x1, y1)")
        g = seeded_rng(self.seed, "segmenter", key, ",".join(f"{v:.3f}" for v in box))
        u_leak, u_pick, u_radius = g.random(3)

        x0, x1 = (
            int(np.clip(np.floor(min(box[0], box[2])), 0, W)),
            int(np.clip(np.ceil(max(box[0], box[2])), 0, W)),
        )
        y0, y1 = (
            int(np.clip(np.floor(min(box[1], box[3])), 0, H)),
            int(np.clip(np.ceil(max(box[1], box[3])), 0, H)),
        )
        mask = np.zeros((H, W), bool)
        empty = BoxMask(mask=mask, score=0.0, latency_s=time.perf_counter() - t0)
        if x1 <= x0 or y1 <= y0:
            return empty
        crop = gt[y0:y1, x0:x1].astype(np.int64)
        crop = np.where(crop > 0, crop, 0)
        n = int(max(crop.max(initial=0), gt.max(initial=0))) + 1
        inside = np.bincount(crop.ravel(), minlength=n)
        inside[0] = 0
        if inside.sum() == 0:
            return empty
        if cfg.pick == "majority":
            chosen = int(np.argmax(inside))
        elif cfg.pick == "bbox":
            chosen = _best_bbox_instance(gt, (x0, y0, x1, y1), inside)
        else:
            total = np.bincount(np.where(gt > 0, gt, 0).ravel().astype(np.int64), minlength=n)
            iou = inside / np.maximum(total + crop.size - inside, 1)
            iou[0] = 0
            chosen = int(np.argmax(iou))
        clean = crop == chosen
        m = clean.copy()
        r_max = min(cfg.max_boundary_px, int(np.floor(cfg.max_boundary_frac * np.sqrt(clean.sum()) + 0.5)))
        radius = (
            min(int(np.floor(u_radius * (2 * r_max + 1))), 2 * r_max) - r_max
        )  # uniform in [-r_max, r_max]
        if u_leak < cfg.leak_rate:
            ring = ndimage.binary_dilation(clean, structure=disc(1)) & ~clean
            touching = np.bincount(crop[ring], minlength=n)
            touching[0] = 0
            touching[chosen] = 0
            if touching.sum() > 0:
                w = inside * (touching > 0)
                cdf = np.cumsum(w) / w.sum()
                neighbour = int(np.searchsorted(cdf, u_pick, side="right"))
                m |= crop == neighbour
        if radius != 0:
            # Work on the whole image so dilation sees real context, then clip back to the box.
            full = np.zeros((H, W), bool)
            full[y0:y1, x0:x1] = m
            op = ndimage.binary_dilation if radius > 0 else ndimage.binary_erosion
            kw = {} if radius > 0 else {"border_value": 1}
            noisy = op(full, structure=disc(abs(radius)), **kw)[y0:y1, x0:x1]
            if noisy.any():  # an erosion that would empty the mask is not applied
                m = noisy
        inter = float((m & clean).sum())
        union = float((m | clean).sum())
        mask[y0:y1, x0:x1] = m
        return BoxMask(mask=mask, score=inter / union if union else 0.0, latency_s=time.perf_counter() - t0)

    def __repr__(self) -> str:
        return f"SimulatedSegmenter({self.name}, {self.cfg})"


# -------------------------------------------------------------------------------------------- factories


def _scalar_fields(cls: type) -> dict[str, type]:
    types = {"int": int, "float": float, "str": str}
    out = {}
    for f in dataclasses.fields(cls):
        t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        if t in types:
            out[f.name] = types[t]
        elif str(t).startswith("Literal"):
            out[f.name] = str
    return out


def make_simulated_grounder(
    spec: str,
    *,
    instances: Sequence[Mapping[str, Any]],
    prompts: Mapping[str, Mapping[str, Sequence[str]]],
    cfg: SimGrounderConfig = SimGrounderConfig(),
    set_queries: Sequence[Mapping[str, Any]] = (),
) -> SimulatedGrounder:
    """Build a :class:`SimulatedGrounder` from ``"sim"``, ``"sim:p=0.3"``, ``"sim:p=0.3,seed=1"``.

    Any numeric :class:`SimGrounderConfig` field may be set too (``"sim:p=0.2,malformed_rate=0"``);
    bad specs raise :class:`ConfigError`. ``set_queries``: the scene's multi-target / absent-object
    queries (``GroundTruth.set_queries``) for :meth:`SimulatedGrounder.ground_multi`.
    """
    fields = {"p": float, "seed": int, **_scalar_fields(SimGrounderConfig)}
    kv = spec_options(spec, fields, "grounder", kind="sim")
    p = kv.pop("p", 0.3)
    seed = kv.pop("seed", 0)
    cfg = dataclasses.replace(cfg, **kv) if kv else cfg
    return SimulatedGrounder(instances, prompts, p=p, seed=seed, cfg=cfg, set_queries=set_queries)


def make_simulated_segmenter(
    spec: str = "sim", *, cfg: SimSegmenterConfig = SimSegmenterConfig()
) -> SimulatedSegmenter:
    """Build a :class:`SimulatedSegmenter` from ``"sim"``, ``"sim:seed=1"``, ``"sim:leak_rate=0.1,pick=majority"``."""
    fields = {"seed": int, **_scalar_fields(SimSegmenterConfig)}
    kv = spec_options(spec, fields, "segmenter", kind="sim")
    seed = kv.pop("seed", 0)
    cfg = dataclasses.replace(cfg, **kv) if kv else cfg
    return SimulatedSegmenter(seed=seed, cfg=cfg)
