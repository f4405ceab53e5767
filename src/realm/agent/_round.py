"""One MLLM round as a pipeline: every view's reply goes on to SAM and the id-map intersection as soon as
it arrives, the stage is told after each answer, and the round may grow or end early.

This is the one place where realm asks a grounder about many views at once. A round runs one
:class:`Stage` (the way gsplat's trainer runs a ``Strategy``): the stage gives the views to ask
(:meth:`Stage.jobs`) and, after each finished answer, sees every answer so far:

* :meth:`Stage.extend` may return more views to ask in the same round (speculative fallback views:
  issued while the round is in flight, they add calls but no sequential round); it is asked until it
  returns some, once;
* :meth:`Stage.decided` may say the outstanding replies can no longer change the outcome; they are then
  dropped (cancelled; recorded as cancelled calls) and the round ends;
* :meth:`Stage.observe` may start work for the next stage (e.g. rendering the likely target's local
  views, :class:`realm.agent._prepare.StagePrep`).

As each reply arrives, SAM and the intersection run for it in one worker thread (SAM calls stay
sequential, so a GPU model is never entered twice at once) while the other replies are outstanding:
:func:`~realm.agent._lmseg.finish_lmseg` for one box, or one box per object with ``Stage.multi`` (the
multi-target prompt of set queries, :func:`finish_multi`).

Two limits bound every round: a call that runs longer than ``call_timeout_s`` is dropped (its view
counts as not grounded), and ``deadline_s`` after the round started every outstanding call is dropped.
A round may also end without its slow tail (``tail``, a :class:`TailRule`): once ``quorum`` of its
replies are in and every outstanding call has run longer than ``grace`` times the median latency of the
replies received so far, the outstanding calls are dropped. Which calls that drops depends on arrival
order, so callers keep it off unless asked (``QueryConfig.tail.drop``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextvars
import dataclasses
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from realm.agent._lmseg import LMSegResult, finish_lmseg
from realm.errors import ConfigError
from realm.models import (
    BoxSegmenter,
    Grounder,
    Grounding,
    MultiGrounding,
    ViewContext,
    book_stage,
    record_call,
)


@dataclass
class ViewJob:
    """One view to ask: its name, render, field id map, ground truth (simulated models) and stage."""

    name: str
    image: np.ndarray
    """(H, W, 3) uint8 render."""
    id_map: np.ndarray
    """(H, W) int field ids."""
    context: ViewContext | None = None
    """The view's ground truth, for simulated models only."""
    stage: str = ""
    """Accounting stage its calls are booked to ("" = the caller's)."""


@dataclass
class SetViewAnswer:
    """One view's multi-target answer: the grounding and one :class:`LMSegResult` per box."""

    view: str
    grounding: MultiGrounding
    boxes: list[LMSegResult] = dataclasses.field(default_factory=list)
    """Box -> mask -> id of each box (in the grounder's order)."""

    @property
    def ids(self) -> set[int]:
        """The instance ids this view names (each once)."""
        return {b.target_id for b in self.boxes if b.target_id is not None}

    def results(self) -> list[LMSegResult]:
        """Its boxes as LMSeg results (one not-found result carrying the explanation when there is none)."""
        if self.boxes:
            return self.boxes
        return [LMSegResult(view=self.view, grounding=self.grounding.first())]


Answer = Any
"""A finished view: :class:`LMSegResult`, or :class:`SetViewAnswer` in a multi-target round."""
Answers = dict[int, Any]
"""Job index -> its finished answer."""


class Stage:
    """What one round asks and how it may grow or end early (see the module docstring). Subclasses
    set ``jobs_`` (or override :meth:`jobs`) and any hook; the defaults never extend, decide or observe."""

    multi: bool = False
    """Ask the multi-target prompt (one answer may name several objects)."""

    def __init__(self, jobs: Sequence[ViewJob] = ()):
        self.jobs_ = list(jobs)

    def jobs(self) -> list[ViewJob]:
        """The views the round starts with."""
        return list(self.jobs_)

    def extend(self, answers: Answers, outstanding: set[int]) -> list[ViewJob]:
        """More views to ask in the same round (none by default)."""
        return []

    def decided(self, answers: Answers, outstanding: set[int]) -> bool:
        """True when the outstanding replies can no longer change the outcome."""
        return False

    def observe(self, answers: Answers, outstanding: set[int]) -> None:
        """Told after each answer; may start work for the next stage."""
        return None


@dataclass
class RoundOutcome:
    """What one round produced."""

    jobs: list[ViewJob]
    """Every job asked (the stage's, then any ``extend`` added), in order."""
    answers: list[Any]
    """One answer per job (a dropped job: not found, ``grounding.error`` says why)."""
    dropped: list[int]
    """Indices of the jobs whose replies were dropped (decided, timeout or deadline)."""
    wall_s: float
    """Seconds from the round's start to its end (grounding, SAM and intersection overlapped)."""
    sam_s: float
    """Seconds spent in the segmenter (inside ``wall_s``)."""
    ids_s: float
    """Seconds spent in the id-map intersection (inside ``wall_s``)."""
    first_sam_s: float | None = None
    """Seconds from the round's start until the first SAM call began (None: no SAM call)."""
    last_reply_s: float | None = None
    """Seconds from the round's start until the last reply that was not dropped arrived."""
    tail_dropped: list[int] = dataclasses.field(default_factory=list)
    """Indices of the jobs dropped by the tail rule (a subset of ``dropped``)."""


@dataclass(frozen=True)
class TailRule:
    """End a round without its slow tail (see the module docstring)."""

    quorum: float
    """Share of the round's calls whose replies must be in before the outstanding ones may be dropped."""
    grace: float
    """The outstanding calls are dropped once each has run this many times the median latency of the
    replies received so far in the round."""

    def __post_init__(self) -> None:
        if not (0.0 <= self.quorum <= 1.0 and self.grace >= 1.0):
            raise ConfigError(
                f"tail rule: quorum {self.quorum:g} must be in [0, 1] and grace {self.grace:g} at least 1"
            )

    def wait_s(
        self, n_calls: int, latencies: Sequence[float], running: Sequence[float | None]
    ) -> float | None:
        """Seconds until the outstanding calls may be dropped (<= 0: now), or None while this rule cannot
        end the round: nothing outstanding, fewer than ``quorum`` of the ``n_calls`` replies in
        (``latencies``: their seconds from call start to reply), or a call still queued (None in
        ``running``: the outstanding calls' seconds since they started)."""
        need = max(1, math.ceil(self.quorum * n_calls - 1e-9))  # 1e-9: 0.7 x 10 is 7 replies, not 8
        if not running or len(latencies) < need or any(r is None for r in running):
            return None
        return self.grace * statistics.median(latencies) - min(r for r in running if r is not None)

    def reason(self) -> str:
        """The ``grounding.error`` of a dropped call."""
        return f"dropped: slow tail (quorum {self.quorum:g} in, past {self.grace:g}x their median latency)"


@dataclass(frozen=True)
class RoundLimits:
    """The limits of every round: concurrency, per-call timeout, deadline and the tail rule."""

    concurrency: int = 8
    call_timeout_s: float = 60.0
    deadline_s: float = 180.0
    tail: TailRule | None = None


def _box_grounding(m: MultiGrounding, k: int) -> Grounding:
    """Box ``k`` of ``m`` as a single-object answer (the latency is booked on the first box only)."""
    one = MultiGrounding(
        (m.boxes[k],),
        explanation=m.explanation,
        raw_text=m.raw_text,
        latency_s=m.latency_s if k == 0 else 0.0,
        extra=m.extra,
    )
    return one.first()


def finish_multi(job: ViewJob, grounding: MultiGrounding, segmenter: BoxSegmenter) -> SetViewAnswer:
    """Box -> mask -> id for every box of one view's multi-target answer."""
    boxes = [
        finish_lmseg(
            job.name, job.image, job.id_map, _box_grounding(grounding, k), segmenter, context=job.context
        )
        for k in range(len(grounding.boxes))
    ]
    return SetViewAnswer(job.name, grounding, boxes)


async def _ask(grounder: Grounder, job: ViewJob, query: str, multi: bool) -> Any:
    """The grounder's answer for one view (its coroutine when it has one, else a worker thread); with
    ``multi`` its multi-target call (a grounder without one answers one box at most)."""
    kw: dict[str, Any] = {} if job.context is None else {"context": job.context}
    if not multi:
        native = getattr(grounder, "aground", None)
        if native is not None:
            return await native(job.image, query, **kw)
        return await asyncio.to_thread(grounder.ground, job.image, query, **kw)
    native = getattr(grounder, "aground_multi", None)
    if native is not None:
        return await native(job.image, query, **kw)
    sync = getattr(grounder, "ground_multi", None)
    if sync is not None:
        return await asyncio.to_thread(sync, job.image, query, **kw)
    return MultiGrounding.from_grounding(await asyncio.to_thread(grounder.ground, job.image, query, **kw))


def _dropped(job: ViewJob, why: str, multi: bool) -> Any:
    g = Grounding(found=False, box_xyxy=None, error=why)
    if multi:
        return SetViewAnswer(job.name, MultiGrounding.from_grounding(g))
    return LMSegResult(view=job.name, grounding=g)


class Round:
    """One round of ``stage`` (see the module docstring): :meth:`run` it once."""

    def __init__(
        self, grounder: Grounder, segmenter: BoxSegmenter, query: str, stage: Stage, limits: RoundLimits
    ):
        self.grounder, self.segmenter, self.query, self.stage, self.limits = (
            grounder,
            segmenter,
            query,
            stage,
            limits,
        )
        self.records = getattr(grounder, "records_calls", False)
        self.jobs: list[ViewJob] = stage.jobs()
        self.answers: Answers = {}
        self.dropped: list[int] = []
        self.tail_dropped: list[int] = []
        self.tasks: dict[int, asyncio.Task] = {}
        self.started: dict[int, float] = {}  # job index -> its call's start (a slot taken)
        self.replied: dict[int, float] = {}  # job index -> seconds from its call's start to its reply
        self.first_sam: list[float] = []
        self.last_reply: list[float] = []
        self.extended = False
        self.t0 = 0.0

    # ---------------------------------------------------------------- one call
    async def _ground(self, i: int) -> Any:
        job = self.jobs[i]
        if job.stage:
            book_stage(job.stage)  # this task's own context
        issued = time.perf_counter()
        async with self._sem:
            t1 = self.started[i] = time.perf_counter()
            try:
                g = await asyncio.wait_for(
                    _ask(self.grounder, job, self.query, self.stage.multi), timeout=self.limits.call_timeout_s
                )
            except BaseException:
                if not self.records:
                    record_call("mllm", issued=issued, ok=False, cancelled=True)
                raise
        if not self.records:
            wh = (int(job.image.shape[1]), int(job.image.shape[0]))
            record_call("mllm", issued=issued, image_wh=wh, orig_wh=wh, ok=g.error is None)
        self.replied[i] = time.perf_counter() - t1
        if not g.latency_s:
            g = dataclasses.replace(g, latency_s=self.replied[i])
        return g

    def _finish(self, i: int, g: Any) -> Any:
        job = self.jobs[i]
        if self.stage.multi:
            if g.boxes:
                self.first_sam.append(time.perf_counter() - self.t0)
            return finish_multi(job, g, self.segmenter)
        if g.found and g.box_xyxy is not None:
            self.first_sam.append(time.perf_counter() - self.t0)
        return finish_lmseg(job.name, job.image, job.id_map, g, self.segmenter, context=job.context)

    async def _one(self, i: int) -> None:
        g = await self._ground(i)
        self.last_reply.append(time.perf_counter() - self.t0)
        ctx = contextvars.copy_context()
        loop = asyncio.get_running_loop()
        self.answers[i] = await loop.run_in_executor(self._pool, ctx.run, self._finish, i, g)

    def _start(self, i: int) -> None:
        self.tasks[i] = asyncio.ensure_future(self._one(i))

    # ---------------------------------------------------------------- bookkeeping
    def _drop(self, idx: list[int], why: str) -> None:
        for i in idx:
            self.tasks[i].cancel()
            self.dropped.append(i)
            self.answers[i] = _dropped(self.jobs[i], why, self.stage.multi)

    def _waiting(self) -> list[int]:
        """The jobs whose replies have not come (a job whose reply came may still be in SAM)."""
        return [i for i in self.tasks if i not in self.replied and i not in self.answers]

    def _tail_wait(self) -> float | None:
        """:meth:`TailRule.wait_s` for the calls still waiting, now (None: no rule, or it cannot apply)."""
        tail, waiting = self.limits.tail, self._waiting()
        if tail is None or not waiting:
            return None
        now = time.perf_counter()
        running = [now - self.started[i] if i in self.started else None for i in waiting]
        return tail.wait_s(len(self.jobs), list(self.replied.values()), running)

    def _failed(self, done: set[asyncio.Task]) -> None:
        """Record the calls among ``done`` that raised (timeouts, transport errors) as dropped."""
        for i, t in self.tasks.items():
            if t in done and i not in self.answers:
                exc = t.exception()
                why = "timeout" if isinstance(exc, TimeoutError) else type(exc).__name__
                self.answers[i] = _dropped(
                    self.jobs[i],
                    f"dropped: call {why} ({self.limits.call_timeout_s:g} s limit)",
                    self.stage.multi,
                )
                self.dropped.append(i)

    def _consult(self) -> bool:
        """Ask the stage to extend, observe and decide after an answer; True: the round ends now."""
        outstanding = {i for i in self.tasks if i not in self.answers}
        if not self.extended:
            more = self.stage.extend(dict(self.answers), outstanding)
            if more:
                self.extended = True
                for job in more:
                    self.jobs.append(job)
                    self._start(len(self.jobs) - 1)
                outstanding = {i for i in self.tasks if i not in self.answers}
        self.stage.observe(dict(self.answers), outstanding)
        if outstanding and self.stage.decided(dict(self.answers), outstanding):
            self._drop(sorted(outstanding), "dropped: the votes already decided")
            return True
        return False

    # ---------------------------------------------------------------- the loop
    async def _loop(self) -> None:
        deadline = self.limits.deadline_s
        while True:
            pending = {t for i, t in self.tasks.items() if i not in self.answers and i not in self.dropped}
            if not pending:
                return
            left = deadline - (time.perf_counter() - self.t0)
            if left <= 0:
                self._drop(
                    [i for i, t in self.tasks.items() if t in pending],
                    f"dropped: round deadline {deadline:g} s",
                )
                return
            wait = self._tail_wait()
            if wait is not None and wait <= 0 and self.limits.tail is not None:
                self.tail_dropped.extend(self._waiting())
                self._drop(self._waiting(), self.limits.tail.reason())
                continue  # the replies already in still finish (SAM)
            timeout = left if wait is None else min(left, wait)
            done, _ = await asyncio.wait(pending, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                continue  # the tail rule's wait (or the deadline) ran out: check again
            self._failed(done)
            if self._consult():
                return

    async def run(self) -> RoundOutcome:
        """Ask every job's view and finish each answer as it arrives."""
        self.t0 = time.perf_counter()
        self._sem = asyncio.Semaphore(max(1, self.limits.concurrency))
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="realm-lmseg")
        for i in range(len(self.jobs)):
            self._start(i)
        try:
            await self._loop()
        finally:
            for t in self.tasks.values():
                if not t.done():
                    t.cancel()
            await asyncio.gather(*self.tasks.values(), return_exceptions=True)
            self._pool.shutdown(wait=True)
        return self._outcome()

    def _outcome(self) -> RoundOutcome:
        out = [self.answers[i] for i in range(len(self.jobs))]
        results = [b for a in out for b in (a.boxes if isinstance(a, SetViewAnswer) else [a])]
        return RoundOutcome(
            self.jobs,
            out,
            sorted(self.dropped),
            time.perf_counter() - self.t0,
            sum(a.timings.get("sam", 0.0) for a in results),
            sum(a.timings.get("ids", 0.0) for a in results),
            first_sam_s=min(self.first_sam) if self.first_sam else None,
            last_reply_s=max(self.last_reply) if self.last_reply else None,
            tail_dropped=sorted(self.tail_dropped),
        )


def run_round(
    grounder: Grounder,
    segmenter: BoxSegmenter,
    query: str,
    stage: Stage | Sequence[ViewJob],
    limits: RoundLimits = RoundLimits(),
) -> RoundOutcome:
    """Run one round of ``stage`` (a :class:`Stage`, or plain jobs: a stage without hooks); see the
    module docstring. Works from inside a running event loop too (then in a worker thread)."""
    st = stage if isinstance(stage, Stage) else Stage(stage)
    coro = Round(grounder, segmenter, query, st, limits).run()
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    ctx = contextvars.copy_context()
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        return ex.submit(ctx.run, asyncio.run, coro).result()


def vote_decided(votes: dict[int, int], outstanding: int, *, margin: int = 1) -> bool:
    """True when ``outstanding`` further votes, all for the runner-up, would still leave the leader at
    least ``margin`` votes ahead (so neither the winner nor a ``margin``-based decision can change)."""
    if not votes:
        return False
    ranked = sorted(votes.values(), reverse=True) + [0]
    return ranked[0] - ranked[1] - outstanding >= max(1, margin)
