"""The query router: explicit noun phrases go to a concept segmenter, sentences that need reasoning to
the MLLM; and the concept path itself (a query answered with no MLLM call).

**The rule** (:func:`is_noun_phrase`, applied by :func:`choose_route` when ``route="auto"``): the query
is split at commas and at the word "and"; it is an explicit noun phrase when every part

- has at most :data:`MAX_PHRASE_WORDS` words, made only of letters, digits, hyphens and apostrophes
  (no "?" or other punctuation),
- does not start with a question or request word (:data:`QUESTION_STARTS`: what, which, where, find,
  something, I, could, ...), and
- contains none of the words that ask for relations, purposes or reasoning (:data:`REASONING_WORDS`:
  for, to, on, in, near, left, closest, that, if, my, would, ...).

So "the red mug", "all the chairs" and "the red mug and the blue mug" are noun phrases; "what would I
drink coffee from?", "the cup for hot drinks" and "the mug on the floor" are not. With ``route="auto"``
a noun phrase goes to the concept path when a concept segmenter is configured (a segmenter that answers
concept prompts: ``sam3:DIR`` with a detector, ``sim-concept``); everything else goes to the MLLM. ``route="concept"`` or ``"mllm"`` overrides the rule (``--route``).
The result says which path answered (``QueryResult.route``) and why (``route_reason``).

**The concept path** (:func:`run_concept_query`) runs the REALM stages with the concept segmenter in the
place of MLLM + SAM: the candidate views (the top ``n_global + fallback_views`` by distinct ids, the
views the MLLM path would ask at most in its global and fallback rounds) are segmented in one batch; in
each view the most confident instance names the field id under its mask (the same intersection as
LMSeg); the ids vote, the winner's coarse mask gives the local views and close-ups, which are segmented
in a second batch; in each the instance overlapping the target's rendered region most gives the local
mask, kept when that IoU is at least ``min_local_iou``; the kept masks refine the 3D mask as on the MLLM
path. No verification close-ups: one batch already holds every candidate view. The accounting shows
0 MLLM calls and 0 rounds; each image segmented is one segmenter call.

A query for several targets ("all the chairs", ``targets="many"``) on the concept path runs the set
path (:mod:`realm.agent._set_query`: set voting, "not found" an answer) with
:class:`~realm.models.ConceptGrounder` as its grounder: every instance of the phrase in a view
is one box, which the box segmenter turns into a mask as usual; again no MLLM call.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, Literal

import numpy as np

from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult, id_under_mask
from realm.agent._query import QueryEngine, QueryResult, RenderedViews
from realm.agent._single import leader, render_local_views, vote
from realm.agent._timing import ORACLE_KEY, StageTimer
from realm.agent._views import top_by_distinct_ids
from realm.errors import ConfigError
from realm.models import (
    ConceptMasks,
    ConceptSegmenter,
    Grounding,
    QueryAccounting,
    answers_concepts,
    record_call,
    segment_concept_many,
)

Route = Literal["auto", "concept", "mllm"]
ROUTES: tuple[str, ...] = ("auto", "concept", "mllm")
"""The values of ``--route``."""

MAX_PHRASE_WORDS = 6
"""A part of a noun-phrase query has at most this many words ("the small dark green coffee mug")."""
QUESTION_STARTS = frozenset(
    "what which where who whom whose how why when something anything somewhere someone find show give "
    "get bring locate point i can could would should is are do does please".split()
)
"""A part starting with one of these words is a question or a request, not a noun phrase."""
REASONING_WORDS = frozenset(
    "for to that which who whose where when if because so than as like closest nearest farthest furthest "
    "next near beside besides left right behind front between above below under underneath over on in "
    "inside into onto with without of from by at me my mine i you your we our use used using need needs "
    "want could would should will might must".split()
)
"""A part containing one of these words asks for a relation, a purpose or reasoning (the MLLM's job).
("can" is not one: "the soda can" is a noun phrase; "can you ..." starts with a request word.)"""
_WORD = re.compile(r"^[a-z0-9][a-z0-9'\-]*$")
_SPLIT = re.compile(r",|\band\b")


def is_noun_phrase(query: str) -> bool:
    """Whether ``query`` is an explicit noun phrase (or a list of them) by the rule of the module docstring."""
    parts = [p.split() for p in _SPLIT.split(str(query).lower())]
    if not parts or any(not p for p in parts):
        return False
    for words in parts:
        if len(words) > MAX_PHRASE_WORDS or words[0] in QUESTION_STARTS:
            return False
        if any(not _WORD.match(w) or w in REASONING_WORDS for w in words):
            return False
    return True


def choose_route(query: str, route: str, concept: object | None, *, many: bool = False) -> tuple[str, str]:
    """("concept" or "mllm", why) for ``query`` under ``route`` ("auto", "concept", "mllm"); ``concept``:
    the configured concept segmenter (None: none); ``many``: the query asks for several targets (said in
    the reason). ConfigError for a route that cannot be taken."""
    if route not in ROUTES:
        raise ConfigError(f"route {route!r}: expected one of {', '.join(ROUTES)}")
    has = concept is not None and answers_concepts(concept)
    if route == "concept":
        if not has:
            raise ConfigError("--route concept needs a concept segmenter (--sam sam3:DIR or sim-concept)")
        return "concept", "asked for (--route concept)"
    if route == "mllm":
        return "mllm", "asked for (--route mllm)"
    if not has:
        return "mllm", "no concept segmenter configured"
    if is_noun_phrase(query):
        return "concept", "an explicit noun phrase" + (" (several targets)" if many else "")
    return "mllm", "the sentence needs reasoning (not a plain noun phrase)"


def _concept_answers(
    engine: QueryEngine,
    concept: ConceptSegmenter,
    phrase: str,
    rv: RenderedViews,
    timer: StageTimer,
    key: str,
    pick: Callable[[ConceptMasks, int], int | None],
) -> list[LMSegResult]:
    """Segment ``phrase`` in every view of ``rv`` (one batch) and name each view's field id; ``pick``
    chooses the instance of view i that answers (None: none). Timed as 'sam_{key}' and 'ours_{key}_ids'."""
    contexts = engine.view_contexts(rv, timer)
    t0 = time.perf_counter()
    answers = segment_concept_many(concept, rv.images, phrase, keys=list(rv.cameras.names), contexts=contexts)
    if not getattr(concept, "records_calls", False):  # e.g. the simulated concept segmenter
        for im in rv.images:
            wh = (int(im.shape[1]), int(im.shape[0]))
            record_call("sam", issued=t0, image_wh=wh, orig_wh=wh)
    dt = time.perf_counter() - t0
    timer.book(f"sam_{key}", dt)
    out = []
    with timer.add(f"ours_{key}_ids"):
        for i, a in enumerate(answers):
            j = pick(a, i)
            share = dt / max(1, len(answers))
            if j is None:
                g = Grounding(found=False, box_xyxy=None, error=a.error, extra={"route": "concept"})
                out.append(LMSegResult(view=rv.cameras.names[i], grounding=g, timings={"sam": share}))
                continue
            inst = a.instances[j]
            g = Grounding(
                found=True,
                box_xyxy=inst.box_xyxy,
                label=phrase,
                extra={"route": "concept", "score": inst.score, "instances": len(a.instances)},
            )
            tid, share_id = id_under_mask(inst.mask, rv.id_maps[i], inst.box_xyxy)
            out.append(
                LMSegResult(
                    view=rv.cameras.names[i],
                    grounding=g,
                    mask=inst.mask,
                    target_id=tid,
                    score=share_id,
                    mask_score=inst.score,
                    timings={"sam": share},
                )
            )
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = float((a | b).sum())
    return float((a & b).sum()) / union if union else 0.0


def run_concept_query(
    engine: QueryEngine,
    query: str,
    concept: ConceptSegmenter,
    *,
    cfg: QueryConfig | None = None,
    on_stage: Callable[[str], None] | None = None,
    reason: str = "",
) -> QueryResult:
    """Answer ``query`` on the concept path (see the module docstring): no MLLM call."""
    cfg = cfg or engine.cfg
    stage = on_stage or (lambda _s: None)
    timer = StageTimer(engine.clock)
    acc = QueryAccounting()
    n = engine.scene.num_gaussians
    _ = engine.labels
    t_all = engine.clock()
    with acc.activate():
        stage("global views (concept segmenter)")
        with timer.add("ours_global_views", exclude=ORACLE_KEY):
            cand = engine.candidate_views(cfg)
            k = cfg.n_global + max(0, cfg.fallback_views) if cfg.use_global else 1
            if cfg.topk_ids:
                pos = top_by_distinct_ids(cand.id_maps, k, min_pixels=cfg.min_id_pixels)
            else:
                pos = list(range(min(k, len(cand.images))))
            asked = cand.subset(pos)
        with acc.stage("concept_global"):
            answers = _concept_answers(engine, concept, query, asked, timer, "global", _most_confident)
        with timer.add("ours_vote"):
            votes, scores = vote(answers)
        common: dict[str, Any] = dict(
            query=query,
            global_answers=answers,
            global_views=list(asked.cameras.names),
            timings=timer.seconds,
            config=asdict(cfg),
            route="concept",
            route_reason=reason,
        )
        if not votes:
            empty = np.zeros(n, bool)
            result = QueryResult(
                **common,
                found=False,
                target_id=None,
                mask3d=empty,
                coarse_mask3d=empty,
                message="not found: the concept segmenter found the phrase in no global view",
            )
        else:
            result = _local(engine, concept, query, cfg, cand, votes, scores, timer, acc, stage, common)
    timer.finish(engine.clock() - t_all)
    result.accounting = acc.summary()
    return result


def _most_confident(a: ConceptMasks, _view: int) -> int | None:
    """The first instance (answers come most confident first), or None when there is none."""
    return 0 if a.instances else None


def _local(
    engine: QueryEngine,
    concept: ConceptSegmenter,
    query: str,
    cfg: QueryConfig,
    cand: RenderedViews,
    votes: Counter[int],
    scores: dict[int, float],
    timer: StageTimer,
    acc: QueryAccounting,
    stage: Callable[[str], None],
    common: dict[str, Any],
) -> QueryResult:
    """The winner's coarse mask, its local views segmented, the refinement (the concept path's second half)."""
    target = leader(votes, scores)
    with timer.add("ours_coarse"):
        coarse = engine.coarse(target, cfg)
    common.update(found=True, target_id=target, coarse_mask3d=coarse, votes=dict(votes), vote_scores=scores)
    if not cfg.use_local or coarse.sum() == 0:
        return QueryResult(**common, mask3d=coarse.copy())
    stage("local views (concept segmenter)")
    with timer.add("ours_local_views", exclude=ORACLE_KEY):
        local = render_local_views(engine, cfg, cand, target, coarse)
    if local is None:
        return QueryResult(
            **common, mask3d=coarse.copy(), message="no local view sees the target; coarse mask kept"
        )
    regions = [m == target for m in local.id_maps]

    def overlap(a: ConceptMasks, i: int) -> int | None:
        fits = [_iou(inst.mask, regions[i]) for inst in a.instances]
        return int(np.argmax(fits)) if fits and max(fits) > 0 else None

    with acc.stage("concept_local"):
        lanswers = _concept_answers(engine, concept, query, local, timer, "local", overlap)
    keep = [
        i
        for i, a in enumerate(lanswers)
        if a.mask is not None and (a.target_id == target or _iou(a.mask, regions[i]) >= cfg.min_local_iou)
    ]
    refined = coarse.copy()
    if keep:
        stage("refinement")
        with timer.add("ours_refine"), acc.stage("refine"):
            masks = [m for m in (lanswers[i].mask for i in keep) if m is not None]
            refined = engine.refine(
                coarse,
                local.cameras[keep],
                masks,
                [regions[i] for i in keep],
                timings=timer.seconds,
                target_id=target,
                cfg=cfg,
            )
    return QueryResult(
        **common,
        mask3d=refined,
        local_answers=lanswers,
        local_views=[local.cameras.names[i] for i in keep],
    )
