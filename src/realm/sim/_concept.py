"""A SIMULATED concept segmenter (SAM 3 stand-in): a noun phrase -> every instance of it in a view.

An EVALUATION TOOL, not a model: it reads the view's ground truth (``context=``, a
:class:`realm.models.ViewContext`) and the scene's prompt tables, and errs under this seeded error model
(docs/SIMULATED_MODELS.md, "Simulated concept segmenter"):

1. **What a phrase means.** A phrase resolves to its objects through the scene's tables: an object's
   explicit prompts and its name mean that object, an explicit set query ("all the mugs", "the red mug
   and the blue mug") means its targets. Implicit prompts (questions, descriptions by function) and
   anything else resolve to nothing: a concept segmenter matches noun phrases, it does not reason, so
   it answers "no instance" (the query router sends such sentences to the MLLM).
2. **Misses.** Each meant instance visible in the view (at least ``min_visible_px`` pixels) is missed
   with probability ``miss_rate``, independently per view.
3. **False positives.** With probability ``false_positive_rate`` one other visible object is returned
   too, drawn among the meant objects' category first (look-alikes), else among every visible object.
4. **Masks.** Each returned instance's mask is what :class:`~realm.sim.SimulatedSegmenter` (the same
   boundary-noise and leak model as the simulated SAM) returns for the instance's tight box; its box is
   the tight box of that mask.
5. **Scores.** A meant instance scores uniformly in ``[hit_score_min, 1)``, a false positive in
   ``[false_positive_score_min, hit_score_min)``; instances are returned most confident first.

Every answer is a pure function of ``(seed, view key, phrase)``: call order and threads never change it.
It is also a :class:`~realm.sim.SimulatedSegmenter` (box prompts answer exactly as the simulated SAM).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from realm._util import bounded, check_bounds
from realm.errors import ConfigError, ModelError
from realm.models import ConceptInstance, ConceptMasks, ViewContext, spec_options
from realm.sim._masks import seeded_rng
from realm.sim._models import (
    NEEDS_GT_ERROR,
    SimSegmenterConfig,
    SimulatedSegmenter,
    _as_row,
    _check_image,
    _scalar_fields,
    instance_bbox,
    normalize_query,
)


@dataclass(frozen=True)
class SimConceptConfig:
    """Error model of :class:`SimulatedConceptSegmenter` (see the module docstring)."""

    miss_rate: float = bounded(0.1, ge=0.0, le=1.0)
    """Probability that a visible meant instance is not returned in a view."""
    false_positive_rate: float = bounded(0.1, ge=0.0, le=1.0)
    """Probability that one other visible object is returned too in a view."""
    min_visible_px: int = bounded(40, ge=1)
    """Instances with fewer visible pixels than this are neither returned nor drawn as false positives."""
    hit_score_min: float = 0.6
    """Meant instances score uniformly in [hit_score_min, 1)."""
    false_positive_score_min: float = 0.3
    """False positives score uniformly in [false_positive_score_min, hit_score_min)."""
    distractor_kinds: tuple[str, ...] = ("object", "furniture")
    """Instance kinds a false positive can be (walls and floors never are)."""

    def __post_init__(self) -> None:
        check_bounds(self)
        if not 0.0 <= self.false_positive_score_min <= self.hit_score_min < 1.0:
            raise ConfigError(
                f"SimConceptConfig scores: need 0 <= false_positive_score_min ({self.false_positive_score_min:g})"
                f" <= hit_score_min ({self.hit_score_min:g}) < 1"
            )


class SimulatedConceptSegmenter(SimulatedSegmenter):
    """A SIMULATED concept segmenter that reads the view's ground truth (see the module docstring).

    instances, prompts, set_queries: the synthetic scene's tables (``realm.sim.GroundTruth``).
    """

    answers_concepts = True
    """This model answers concept prompts."""

    def __init__(
        self,
        instances: Sequence[Mapping[str, Any] | Any],
        prompts: Mapping[str, Mapping[str, Sequence[str]]],
        *,
        set_queries: Sequence[Mapping[str, Any]] = (),
        seed: int = 0,
        cfg: SimConceptConfig = SimConceptConfig(),
        segmenter_cfg: SimSegmenterConfig = SimSegmenterConfig(),
    ):
        super().__init__(seed=seed, cfg=segmenter_cfg)
        self.concept_cfg = cfg
        self.name = f"simulated-concept-segmenter(seed={self.seed})"
        self._inst = {int(r["id"]): r for r in (_as_row(i) for i in instances)}
        by_name = {str(r.get("name", "")): iid for iid, r in self._inst.items()}
        self._phrases: dict[str, tuple[int, ...]] = {}
        for obj, texts in prompts.items():
            if str(obj) not in by_name:
                raise ConfigError(f"prompt table: object {obj!r} is not in the instance table")
            iid = by_name[str(obj)]
            explicit = texts.get("explicit", []) if isinstance(texts, Mapping) else []
            for t in [*([explicit] if isinstance(explicit, str) else explicit), str(obj)]:
                self._phrases.setdefault(normalize_query(t), (iid,))
        for rec in set_queries:
            if rec.get("kind", "explicit") != "explicit":
                continue
            names = [str(n) for n in rec.get("targets", [])]
            missing = [n for n in names if n not in by_name]
            if missing:
                raise ConfigError(
                    f"set query {rec.get('text')!r}: target {missing[0]!r} is not in the instance table"
                )
            self._phrases[normalize_query(str(rec.get("text", "")))] = tuple(
                sorted(by_name[n] for n in names)
            )

    def meaning(self, phrase: str) -> tuple[int, ...]:
        """The instance ids ``phrase`` resolves to (empty: none, an absent object or not a noun phrase)."""
        return self._phrases.get(normalize_query(phrase), ())

    def segment_concept(
        self,
        image: np.ndarray | None,
        phrase: str,
        *,
        image_key: str | None = None,
        context: ViewContext | None = None,
    ) -> ConceptMasks:
        """Every instance of ``phrase`` in the view ``context`` describes (pixels unused); deterministic
        in (seed, view key, phrase). Without ``context``: :class:`ModelError`."""
        t0 = time.perf_counter()
        if context is None:
            raise ModelError(f"{self.name}: {NEEDS_GT_ERROR} (pass context=ViewContext(key, gt_ids))")
        gt = context.gt_ids
        _check_image(image, gt, context.key)
        cfg = self.concept_cfg
        q = normalize_query(phrase)
        g = seeded_rng(self.seed, "concept", context.key, q)
        area = np.bincount(np.where(gt > 0, gt, 0).ravel().astype(np.int64))
        visible = [i for i in np.flatnonzero(area >= cfg.min_visible_px).tolist() if i > 0]
        meant = self.meaning(q)
        picks: list[tuple[int, float]] = []
        for iid in meant:  # one draw per meant instance, visible or not: the stream never shifts
            u_miss, u_score = g.random(2)
            if iid in visible and u_miss >= cfg.miss_rate:
                picks.append((iid, cfg.hit_score_min + u_score * (1.0 - cfg.hit_score_min)))
        u_fp, u_pick, u_score = g.random(3)
        others = [
            i
            for i in visible
            if i not in meant and self._inst.get(i, {}).get("kind", "object") in cfg.distractor_kinds
        ]
        if others and u_fp < cfg.false_positive_rate:
            cats = {self._inst[i].get("category") for i in meant if i in self._inst}
            pool = [i for i in others if self._inst[i].get("category") in cats] or others
            lo = cfg.false_positive_score_min
            picks.append(
                (pool[min(int(u_pick * len(pool)), len(pool) - 1)], lo + u_score * (cfg.hit_score_min - lo))
            )
        insts = []
        for iid, score in sorted(picks, key=lambda p: -p[1]):
            box = instance_bbox(gt, iid)
            assert box is not None
            bm = self.segment(image, box, image_key=f"{context.key}#concept", context=context)
            tight = instance_bbox(bm.mask.astype(np.int32), 1) or box
            insts.append(ConceptInstance(mask=bm.mask, box_xyxy=tight, score=float(score)))
        return ConceptMasks(
            phrase,
            tuple(insts),
            latency_s=time.perf_counter() - t0,
            extra={"simulated": True, "model": self.name, "meant": list(meant)},
        )

    def __repr__(self) -> str:
        return f"SimulatedConceptSegmenter({self.name}, {len(self._phrases)} phrases, {self.concept_cfg})"


def make_simulated_concept_segmenter(
    spec: str = "sim-concept",
    *,
    instances: Sequence[Mapping[str, Any] | Any],
    prompts: Mapping[str, Mapping[str, Sequence[str]]],
    set_queries: Sequence[Mapping[str, Any]] = (),
) -> SimulatedConceptSegmenter:
    """Build a :class:`SimulatedConceptSegmenter` from ``"sim-concept"`` or ``"sim-concept:KEY=VALUE,..."``
    (``seed`` and any scalar field of :class:`SimConceptConfig` or :class:`SimSegmenterConfig`)."""
    concept_f, seg_f = _scalar_fields(SimConceptConfig), _scalar_fields(SimSegmenterConfig)
    kv = spec_options(spec, {"seed": int, **concept_f, **seg_f}, "concept segmenter", kind="sim-concept")
    seed = int(kv.pop("seed", 0))
    cfg = dataclasses.replace(SimConceptConfig(), **{k: v for k, v in kv.items() if k in concept_f})
    seg = dataclasses.replace(SimSegmenterConfig(), **{k: v for k, v in kv.items() if k in seg_f})
    return SimulatedConceptSegmenter(
        instances, prompts, set_queries=set_queries, seed=seed, cfg=cfg, segmenter_cfg=seg
    )
