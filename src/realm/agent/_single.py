"""The single-target query as a short list of rounds: global views (with fallback views), the vote
(with verification close-ups when it is close), the coarse mask, the local round and refinement.

Each round is a :class:`~realm.agent._round.Stage` whose hooks read the answers so far: the global
round may add fallback views and end once the vote is decided, the verification round starts
rendering the leader's local views while it runs. The engine (:class:`~realm.agent._query.QueryEngine`)
holds the caches and runs the rounds (:meth:`QueryEngine.ask`).
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import asdict
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult
from realm.agent._round import Answers, Stage, ViewJob, vote_decided
from realm.agent._timing import ORACLE_KEY
from realm.scene import Cameras

if TYPE_CHECKING:
    from realm.agent._query import QueryEngine, QueryResult, QueryRun, RenderedViews

Local = tuple["RenderedViews", list[LMSegResult], list[int]]
"""The local views, their answers and the positions whose masks agree with the target."""


# ------------------------------------------------------------------------------------------ votes


def vote(answers: list[LMSegResult]) -> tuple[Counter[int], dict[int, float]]:
    """Votes (answers naming each id) and scores (sum of their mask shares) of ``answers``."""
    votes: Counter[int] = Counter()
    scores: dict[int, float] = {}
    for a in answers:
        if a.target_id is not None:
            votes[a.target_id] += 1
            scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score
    return votes, scores


def leader(votes: Counter[int], scores: dict[int, float]) -> int:
    """The id that wins ``votes`` (ties: the higher score, then the lower id)."""
    return max(votes, key=lambda k: (votes[k], scores[k], -k))


def add_verify_votes(
    votes: Counter[int], scores: dict[int, float], answers: list[LMSegResult], ranked: list[int]
) -> None:
    """Add the close-up ``answers`` that name one of the ``ranked`` candidates to ``votes`` and ``scores``
    in place: verification decides among the candidates (an id a close-up's mask names that no global
    view voted for is more likely the field's reading of an unfamiliar viewpoint than a new target)."""
    for a in answers:
        if a.target_id in ranked:
            votes[a.target_id] += 1
            scores[a.target_id] = scores.get(a.target_id, 0.0) + a.score


def decide_margin(cfg: QueryConfig) -> int:
    """Votes the leader must keep ahead for outstanding replies to be dropped (``verify_margin`` when
    verification can run, else 1)."""
    verifies = cfg.verify_margin > 0 and cfg.use_global and cfg.verify_views > 0
    return max(1, cfg.verify_margin) if verifies else 1


def undecided(votes: Counter[int], cfg: QueryConfig, *, unseen: int = 0) -> bool:
    """True when the global vote is too close to trust (see ``QueryConfig.verify_margin``): the leader is
    less than ``verify_margin`` votes ahead, counting ``unseen`` dropped replies as votes for the
    runner-up (for no one else when only one id has votes)."""
    m = cfg.verify_margin
    if m <= 0 or not cfg.use_global or cfg.verify_views <= 0:
        return False
    ranked = sorted(votes.values(), reverse=True)
    if len(ranked) < 2 and unseen == 0:
        return False
    runner_up = ranked[1] if len(ranked) > 1 else 0
    return ranked[0] - runner_up - unseen < m


# ------------------------------------------------------------------------------------------ rounds


class GlobalRound(Stage):
    """The global views. Fallback views are asked in the same round when the replies so far all missed
    (``QueryConfig.fallback_after``); outstanding replies are dropped once the vote is decided
    (``QueryConfig.drop_decided``)."""

    def __init__(self, e: QueryEngine, q: QueryRun, cand: RenderedViews, pos: list[int], jobs: list[ViewJob]):
        super().__init__(jobs)
        self.e, self.q, self.cand, self.pos = e, q, cand, pos
        self.n_glob = len(pos)
        self.margin = decide_margin(q.cfg)
        self.fallback: RenderedViews | None = None
        """The fallback views asked in this round (None: none)."""

    def _glob(self, ans: Answers) -> list[LMSegResult]:
        return [a for i, a in ans.items() if i < self.n_glob]

    def extend(self, answers: Answers, outstanding: set[int]) -> list[ViewJob]:
        cfg = self.q.cfg
        if not cfg.use_global or cfg.fallback_views <= 0:
            return []
        glob = self._glob(answers)
        if len(glob) < cfg.fallback_after * self.n_glob or any(a.target_id is not None for a in glob):
            return []
        more = self.e.fallback_positions(cfg, self.cand, self.pos)
        if not more:
            return []
        self.fallback = self.cand.subset(more)
        return self.e.jobs(self.fallback, self.e.view_contexts(self.fallback, self.q.timer), "fallback")

    def decided(self, answers: Answers, outstanding: set[int]) -> bool:
        if not self.q.cfg.drop_decided:
            return False
        out_g = sum(i < self.n_glob for i in outstanding)
        glob = self._glob(answers)
        if any(a.target_id is not None for a in glob):
            # fallback answers would be discarded now; global ones decide when the margin holds
            return out_g == 0 or vote_decided(vote(glob)[0], out_g, margin=self.margin)
        if out_g:
            return False
        fallback = [a for i, a in answers.items() if i >= self.n_glob]
        return vote_decided(vote(fallback)[0], len(outstanding), margin=self.margin)

    def observe(self, answers: Answers, outstanding: set[int]) -> None:
        glob = self._glob(answers)
        counted = glob if any(a.target_id is not None for a in glob) else list(answers.values())
        prepare_local(self.e, self.q, self.cand, *vote(counted))


class FallbackRound(Stage):
    """Further candidates, asked when no global view grounded the query."""

    def __init__(self, e: QueryEngine, q: QueryRun, cand: RenderedViews, jobs: list[ViewJob]):
        super().__init__(jobs)
        self.e, self.q, self.cand = e, q, cand
        self.margin = decide_margin(q.cfg)

    def decided(self, answers: Answers, outstanding: set[int]) -> bool:
        return self.q.cfg.drop_decided and vote_decided(
            vote(list(answers.values()))[0], len(outstanding), margin=self.margin
        )

    def observe(self, answers: Answers, outstanding: set[int]) -> None:
        prepare_local(self.e, self.q, self.cand, *vote(list(answers.values())))


class VerifyRound(Stage):
    """Close-ups of the leading candidates (jobs ``0..n_verify-1``, maybe followed by the leader's local
    views); while it runs, the leader after the close-ups answered so far gets its local views rendered
    (a copy of the votes: they apply after the round)."""

    def __init__(
        self,
        e: QueryEngine,
        q: QueryRun,
        cand: RenderedViews,
        tally: tuple[Counter[int], dict[int, float]],
        ranked: list[int],
        jobs: list[ViewJob],
        n_verify: int,
    ):
        super().__init__(jobs)
        self.e, self.q, self.cand, self.tally, self.ranked, self.n_verify = (
            e,
            q,
            cand,
            tally,
            ranked,
            n_verify,
        )

    def observe(self, answers: Answers, outstanding: set[int]) -> None:
        v, s = Counter(self.tally[0]), dict(self.tally[1])
        add_verify_votes(v, s, [a for i, a in answers.items() if i < self.n_verify], self.ranked)
        prepare_local(self.e, self.q, self.cand, v, s)


# ------------------------------------------------------------------------------------------ stages


def global_stage(e: QueryEngine, q: QueryRun) -> tuple[RenderedViews, list[LMSegResult], Cameras, list[int]]:
    """The candidate views (cached), the global views' answers, cameras and candidate positions (the
    fallback views' too when they were asked in the same round and no global view grounded the query)."""
    cfg = q.cfg
    q.stage("global views")
    with q.timer.add("ours_global_views", exclude=ORACLE_KEY):
        cand = e.candidate_views(cfg)
        if cfg.use_global:
            pos = e.view_order(cfg, cand)[: cfg.n_global]
        else:
            qseed = int(hashlib.sha256(f"{cfg.seed}:{q.text}".encode()).hexdigest()[:8], 16)
            pos = [int(np.random.default_rng(qseed).integers(len(cand.images)))]
        asked = cand.subset(pos)
        jobs = e.jobs(asked, e.view_contexts(asked, q.timer))
    stage = GlobalRound(e, q, cand, pos, jobs)
    with q.acc.stage("global"):
        rnd = e.ask(q, stage, "global", ids_key="ours_vote", tail=e.tail_rule(cfg, global_round=True))
    q.unseen_global += len(rnd.tail_dropped)
    answers = rnd.answers[: len(pos)]
    cams = asked.cameras
    if stage.fallback is not None and not any(a.target_id is not None for a in answers):
        answers = rnd.answers
        cams = Cameras.concat([cams, stage.fallback.cameras])
    return cand, answers, cams, pos


def fallback_stage(
    e: QueryEngine, q: QueryRun, cand: RenderedViews, asked: list[int]
) -> tuple[list[LMSegResult], Cameras | None]:
    """Up to ``fallback_views`` further candidates, asked when no global view grounded the query."""
    more = e.fallback_positions(q.cfg, cand, asked)
    if not more:
        return [], None
    with q.timer.add("ours_fallback_views", exclude=ORACLE_KEY):
        fb = cand.subset(more)
        jobs = e.jobs(fb, e.view_contexts(fb, q.timer))
    with q.acc.stage("fallback"):
        rnd = e.ask(
            q,
            FallbackRound(e, q, cand, jobs),
            "fallback",
            ids_key="ours_vote",
            tail=e.tail_rule(q.cfg, global_round=True),
        )
    q.unseen_global += len(rnd.tail_dropped)
    return rnd.answers, fb.cameras


def verify_views(
    e: QueryEngine, q: QueryRun, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
) -> tuple[RenderedViews | None, list[int]]:
    """Close-ups around each leading candidate id (rendered) and the candidates, by rank."""
    ranked = sorted(votes, key=lambda k: (votes[k], scores[k], -k), reverse=True)[: q.cfg.verify_candidates]
    with q.timer.add("ours_verify_views"):
        rv = q.prep.run(("verify", tuple(ranked)), partial(render_verify_views, e, q.cfg, cand, ranked))
    return rv, ranked


def render_verify_views(
    e: QueryEngine, cfg: QueryConfig, cand: RenderedViews, ranked: list[int]
) -> RenderedViews | None:
    """The close-ups around each of the ``ranked`` candidate ids, rendered (None: none placed)."""
    cams = []
    for c in ranked:
        seen = sorted(((int((m == c).sum()), i) for i, m in enumerate(cand.id_maps)), reverse=True)
        src = [cand.source[i] for n_px, i in seen if n_px >= cfg.min_id_pixels] or [cand.source[seen[0][1]]]
        close = e.closeups_around((e.labels == c).cpu().numpy(), src, cfg.verify_views, cfg)
        if close is not None:
            close.names = [f"verify_id{c}_{n}" for n in close.names]  # unique per render
            cams.append(close)
    return e.render_local_scale(cams, [], cfg)


def verify_stage(
    e: QueryEngine, q: QueryRun, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
) -> list[LMSegResult]:
    """Close-ups around each leading candidate id, asked again; their answers for those candidates add
    to ``votes`` and ``scores`` in place. A close-up of a wrong candidate shows the true target when it
    is nearby (and is answered 'not found' when it is not), one of the right candidate shows it large."""
    rv, ranked = verify_views(e, q, votes, scores, cand)
    if rv is None:
        return []
    with q.timer.add("ours_verify_views", exclude=ORACLE_KEY):
        jobs = e.jobs(rv, e.view_contexts(rv, q.timer))
    stage = VerifyRound(e, q, cand, (votes, scores), ranked, jobs, len(jobs))
    with q.acc.stage("verify"):
        answers = e.ask(q, stage, "verify", ids_key="ours_verify_vote", tail=e.tail_rule(q.cfg)).answers
    with q.timer.add("ours_verify_vote"):
        add_verify_votes(votes, scores, answers, ranked)
    return answers


def verify_local_stage(
    e: QueryEngine, q: QueryRun, votes: Counter[int], scores: dict[int, float], cand: RenderedViews
) -> tuple[list[LMSegResult], tuple[int, Local | None]]:
    """Verification folded into the local round: the close-ups of :func:`verify_stage` and the local
    views of the current leader, asked together. The close-ups' votes apply exactly as in
    :func:`verify_stage`; returns their answers and (leader, its local stage result) for the caller to
    use when the leader still wins after them."""
    lead = leader(votes, scores)
    rv, ranked = verify_views(e, q, votes, scores, cand)
    coarse = e.coarse(lead, q.cfg)
    local = local_views(e, q, cand, lead, coarse) if coarse.sum() > 0 else None
    with q.timer.add("ours_verify_views", exclude=ORACLE_KEY):
        jobs = [] if rv is None else e.jobs(rv, e.view_contexts(rv, q.timer), "verify")
    n_v = len(jobs)
    if local is not None:
        with q.timer.add("ours_local_views", exclude=ORACLE_KEY):
            jobs += e.jobs(local, e.view_contexts(local, q.timer), "local")
    if not jobs:
        return [], (lead, None)
    q.stage("local views")
    stage = VerifyRound(e, q, cand, (votes, scores), ranked, jobs, n_v)
    with q.acc.stage("verify+local"):
        rnd = e.ask(q, stage, "local", ids_key="ours_local_filter", tail=e.tail_rule(q.cfg))
    verify = rnd.answers[:n_v]
    with q.timer.add("ours_verify_vote"):
        add_verify_votes(votes, scores, verify, ranked)
    if local is None:
        return verify, (lead, None)
    lanswers = rnd.answers[n_v:]
    return verify, (lead, (local, lanswers, local_filter(q, local, lanswers, lead)))


def local_views(
    e: QueryEngine, q: QueryRun, cand: RenderedViews, target: int, coarse: np.ndarray
) -> RenderedViews | None:
    """Target-seeing candidates plus close-ups around the target, rendered (None: no view sees it);
    taken from the preparation thread when a round already started them (``prepare_next``)."""
    with q.timer.add("ours_local_views"):
        return q.prep.run(("local", target), partial(render_local_views, e, q.cfg, cand, target, coarse))


def render_local_views(
    e: QueryEngine, cfg: QueryConfig, cand: RenderedViews, target: int, coarse: np.ndarray | None = None
) -> RenderedViews | None:
    """:func:`local_views`' renders, a pure function of ``target`` (``coarse``: its coarse mask when
    already computed)."""
    if coarse is None:
        coarse = e.coarse(target, cfg)
    src_idx = local_sources(cand, target, cfg)
    lcams_list = [e.cameras[src_idx]] if src_idx else []
    close = e.closeups_around(coarse, src_idx, cfg.n_closeups, cfg)
    if close is not None:
        lcams_list.append(close)
    return e.render_local_scale(lcams_list, src_idx, cfg)


def prepare_local(
    e: QueryEngine, q: QueryRun, cand: RenderedViews, votes: Counter[int], scores: dict[int, float]
) -> None:
    """Start rendering the leader's local views when it leads by ``prepare_lead`` votes (a guess: the
    local stage takes them only when the leader is the target)."""
    cfg = q.cfg
    if not q.prep.enabled or not cfg.use_local or not votes:
        return
    ranked = sorted(votes.values(), reverse=True) + [0]
    if ranked[0] - ranked[1] < max(1, cfg.prepare_lead):
        return
    lead = leader(votes, scores)
    if not (e.labels == lead).any():
        return
    fn = partial(render_local_views, e, cfg, cand, lead)
    q.prep.start(("local", lead), fn, supersedes=lambda key: key[0] == "local")


def local_filter(q: QueryRun, local: RenderedViews, lanswers: list[LMSegResult], target: int) -> list[int]:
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


def local_stage(
    e: QueryEngine, q: QueryRun, cand: RenderedViews, target: int, coarse: np.ndarray
) -> Local | None:
    """Target-seeing candidates plus close-ups, asked again; the views, their answers and the positions
    whose masks agree with the target (None when no view sees the target)."""
    q.stage("local views")
    local = local_views(e, q, cand, target, coarse)
    if local is None:
        return None
    with q.timer.add("ours_local_views", exclude=ORACLE_KEY):
        jobs = e.jobs(local, e.view_contexts(local, q.timer))
    with q.acc.stage("local"):
        lanswers = e.ask(
            q, Stage(jobs), "local", ids_key="ours_local_filter", tail=e.tail_rule(q.cfg)
        ).answers
    return local, lanswers, local_filter(q, local, lanswers, target)


def refinement_stage(
    e: QueryEngine, q: QueryRun, coarse: np.ndarray, local: Local, target: int
) -> np.ndarray:
    """The refined 3D mask from the kept local masks (the coarse one when none is kept)."""
    views, answers, keep = local
    if not keep:
        return coarse.copy()
    masks = [answers[i].mask for i in keep]
    refined = e.refine(
        coarse,
        views.cameras[keep],
        [m for m in masks if m is not None],
        [views.id_maps[i] == target for i in keep],
        timings=q.timer.seconds,
        target_id=target,
        cfg=q.cfg,
    )
    return refined


# ------------------------------------------------------------------------------------------ the query


def global_votes(e: QueryEngine, q: QueryRun) -> tuple[RenderedViews, list[LMSegResult], Cameras]:
    """The global stage, and the fallback stage when no global view grounded the query (and the global
    round did not already ask the fallback views)."""
    cfg = q.cfg
    cand, answers, asked, pos = global_stage(e, q)
    tried_fallback = len(asked) > len(pos)
    if not any(a.target_id is not None for a in answers) and cfg.use_global and cfg.fallback_views > 0:
        if not tried_fallback:
            more, fb_cams = fallback_stage(e, q, cand, pos)
            answers = answers + more
            if fb_cams is not None:
                asked = Cameras.concat([asked, fb_cams])
    return cand, answers, asked


def answer(e: QueryEngine, q: QueryRun) -> QueryResult:
    """Ground ``q``: global (and fallback) views, the vote (verified when close), the coarse mask, the
    local round and refinement."""
    from realm.agent._query import QueryResult

    cfg, n = q.cfg, e.scene.num_gaussians
    cand, answers, asked = global_votes(e, q)
    with q.timer.add("ours_vote"):
        votes, scores = vote(answers)
    common: dict[str, Any] = dict(
        query=q.text, global_answers=answers, global_views=list(asked.names), timings=q.timer.seconds
    )
    common["config"] = asdict(cfg)
    if not votes:
        empty = np.zeros(n, bool)
        why = "not found: no global view grounded the query"
        return QueryResult(
            **common, found=False, target_id=None, mask3d=empty, coarse_mask3d=empty, message=why
        )
    verify: list[LMSegResult] = []
    folded: tuple[int, Local | None] | None = None
    if undecided(votes, cfg, unseen=q.unseen_global):
        q.stage("verification close-ups (MLLM)")
        if cfg.fold_verification and cfg.use_local:
            verify, folded = verify_local_stage(e, q, votes, scores, cand)
        else:
            verify = verify_stage(e, q, votes, scores, cand)
    target = leader(votes, scores)
    with q.timer.add("ours_coarse"):
        coarse = e.coarse(target, cfg)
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
        local = local_stage(e, q, cand, target, coarse)
    if local is None:
        return QueryResult(
            **common, mask3d=coarse.copy(), message="no local view sees the target; coarse mask kept"
        )
    q.stage("refinement")
    with q.timer.add("ours_refine"), q.acc.stage("refine"):
        refined = refinement_stage(e, q, coarse, local, target)
    lviews, lanswers, keep = local
    return QueryResult(
        **common, mask3d=refined, local_answers=lanswers, local_views=[lviews.cameras.names[i] for i in keep]
    )


def local_sources(cand: RenderedViews, target: int, cfg: QueryConfig) -> list[int]:
    """Training indices of the candidate views that show ``target`` (at least ``min_id_pixels``), most
    pixels first, at most ``max_local_views``: the local stage's training views and close-up sources."""
    seen = [(int((m == target).sum()), i) for i, m in enumerate(cand.id_maps)]
    pos = [i for c, i in sorted(seen, reverse=True) if c >= cfg.min_id_pixels][: cfg.max_local_views]
    return [cand.source[i] for i in pos]
