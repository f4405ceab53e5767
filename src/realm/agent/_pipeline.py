"""One MLLM round as a pipeline: every view's reply goes on to SAM and the id-map intersection as soon as
it arrives, the votes are checked after each answer, and the round may grow or end early.

A round asks the grounder about a set of views (at most ``concurrency`` requests in flight). As each
reply arrives, :func:`~realm.agent._lmseg.finish_lmseg` (SAM + intersection) runs for it in one worker
thread (SAM calls stay sequential, so a GPU model is never entered twice at once) while the other
replies are still outstanding. After each finished answer the caller's hooks see every answer so far:

* ``extend(answers, outstanding)`` may return more views to ask in the same round (speculative fallback
  views: issued while the round is in flight, they add calls but no sequential round);
* ``decide(answers, outstanding)`` may say the outstanding replies can no longer change the outcome;
  they are then dropped (cancelled; recorded as cancelled calls) and the round ends;
* ``observe(answers, outstanding)`` may start work for the next stage (its return value is ignored:
  e.g. rendering the likely target's local views, :class:`realm.agent._prepare.StagePrep`).

Two limits bound every round: a call that runs longer than ``call_timeout_s`` is dropped (its view
counts as not grounded), and ``deadline_s`` after the round started every outstanding call is dropped.
A round is never waited for indefinitely.

A round may also end without its slow tail (``tail``, a :class:`TailRule`): once ``quorum`` of its
replies are in and every outstanding call has run longer than ``grace`` times the median latency of the
replies received so far, the outstanding calls are dropped (cancelled; recorded as cancelled calls;
their views count as not grounded). Which calls that drops depends on arrival order, so callers keep it
off unless asked (``QueryConfig.drop_tail``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextvars
import dataclasses
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from realm.agent._lmseg import LMSegResult, finish_lmseg
from realm.errors import ConfigError
from realm.models import BoxSegmenter, Grounder, Grounding, ViewContext, book_stage, record_call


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


Answers = dict[int, LMSegResult]
"""Job index -> its finished answer."""
Hook = Callable[[Answers, set[int]], object]


@dataclass
class RoundOutcome:
    """What one round produced."""

    jobs: list[ViewJob]
    """Every job asked (the given ones, then any ``extend`` added), in order."""
    answers: list[LMSegResult]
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


def _dropped(job: ViewJob, why: str) -> LMSegResult:
    return LMSegResult(view=job.name, grounding=Grounding(found=False, box_xyxy=None, error=why))


async def _run(
    grounder: Grounder,
    segmenter: BoxSegmenter,
    query: str,
    jobs: list[ViewJob],
    *,
    concurrency: int,
    call_timeout_s: float,
    deadline_s: float,
    decide: Hook | None,
    extend: Hook | None,
    observe: Hook | None = None,
    tail: TailRule | None = None,
) -> RoundOutcome:
    t0 = time.perf_counter()
    sem = asyncio.Semaphore(max(1, concurrency))
    native = getattr(grounder, "aground", None)
    records = getattr(grounder, "records_calls", False)
    loop = asyncio.get_running_loop()
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="realm-lmseg")
    jobs = list(jobs)
    answers: Answers = {}
    dropped: list[int] = []
    tasks: dict[int, asyncio.Task] = {}
    first_sam: list[float] = []
    last_reply: list[float] = []
    started: dict[int, float] = {}  # job index -> its call's start (a slot taken)
    replied: dict[int, float] = {}  # job index -> seconds from its call's start to its reply
    tail_dropped: list[int] = []

    async def ground(i: int) -> Grounding:
        job = jobs[i]
        if job.stage:
            book_stage(job.stage)  # this task's own context
        kw = {} if job.context is None else {"context": job.context}
        issued = time.perf_counter()
        async with sem:
            t1 = started[i] = time.perf_counter()
            if native is not None:
                coro = native(job.image, query, **kw)
            else:
                coro = asyncio.to_thread(grounder.ground, job.image, query, **kw)
            try:
                g = await asyncio.wait_for(coro, timeout=call_timeout_s)
            except BaseException:
                if not records:
                    record_call("mllm", issued=issued, ok=False, cancelled=True)
                raise
        if not records:
            wh = (int(job.image.shape[1]), int(job.image.shape[0]))
            record_call("mllm", issued=issued, image_wh=wh, orig_wh=wh, ok=g.error is None)
        replied[i] = time.perf_counter() - t1
        if not g.latency_s:
            g = dataclasses.replace(g, latency_s=replied[i])
        return g

    async def one(i: int) -> None:
        job = jobs[i]
        g = await ground(i)
        last_reply.append(time.perf_counter() - t0)

        def finish() -> LMSegResult:
            if g.found and g.box_xyxy is not None:
                first_sam.append(time.perf_counter() - t0)
            return finish_lmseg(job.name, job.image, job.id_map, g, segmenter, context=job.context)

        ctx = contextvars.copy_context()
        answers[i] = await loop.run_in_executor(pool, ctx.run, finish)

    def start(i: int) -> None:
        tasks[i] = asyncio.ensure_future(one(i))

    def drop(idx: list[int], why: str) -> None:
        for i in idx:
            tasks[i].cancel()
            dropped.append(i)
            answers[i] = _dropped(jobs[i], why)

    def waiting() -> list[int]:
        """The jobs whose replies have not come (a job whose reply came may still be in SAM)."""
        return [i for i in tasks if i not in replied and i not in answers]

    def tail_wait() -> float | None:
        """:meth:`TailRule.wait_s` for the calls still waiting, now (None: no rule, or it cannot apply)."""
        if tail is None or not waiting():
            return None
        now = time.perf_counter()
        running = [now - started[i] if i in started else None for i in waiting()]
        return tail.wait_s(len(jobs), list(replied.values()), running)

    for i in range(len(jobs)):
        start(i)
    extended = False
    try:
        while True:
            pending = {t for i, t in tasks.items() if i not in answers and i not in dropped}
            if not pending:
                break
            left = deadline_s - (time.perf_counter() - t0)
            if left <= 0:
                late = [i for i, t in tasks.items() if t in pending]
                drop(late, f"dropped: round deadline {deadline_s:g} s")
                break
            wait = tail_wait()
            if wait is not None and wait <= 0 and tail is not None:
                tail_dropped.extend(waiting())
                drop(waiting(), tail.reason())
                continue  # the replies already in still finish (SAM)
            timeout = left if wait is None else min(left, wait)
            done, _ = await asyncio.wait(pending, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                continue  # the tail rule's wait (or the deadline) ran out: check again
            for i, t in tasks.items():
                if t in done and i not in answers:
                    exc = t.exception()
                    why = "timeout" if isinstance(exc, TimeoutError) else type(exc).__name__
                    answers[i] = _dropped(jobs[i], f"dropped: call {why} ({call_timeout_s:g} s limit)")
                    dropped.append(i)
            outstanding = {i for i in tasks if i not in answers}
            if extend is not None and not extended:
                more = extend(dict(answers), outstanding)
                if more:
                    extended = True
                    for job in more:  # type: ignore[attr-defined]
                        jobs.append(job)
                        start(len(jobs) - 1)
                    outstanding = {i for i in tasks if i not in answers}
            if observe is not None:
                observe(dict(answers), outstanding)
            if outstanding and decide is not None and decide(dict(answers), outstanding):
                drop(sorted(outstanding), "dropped: the votes already decided")
                break
    finally:
        for t in tasks.values():
            if not t.done():
                t.cancel()
        await asyncio.gather(*tasks.values(), return_exceptions=True)
        pool.shutdown(wait=True)
    out = [answers[i] for i in range(len(jobs))]
    sam = sum(a.timings.get("sam", 0.0) for a in out)
    ids = sum(a.timings.get("ids", 0.0) for a in out)
    kept = [t for t in last_reply]
    return RoundOutcome(
        jobs,
        out,
        sorted(dropped),
        time.perf_counter() - t0,
        sam,
        ids,
        first_sam_s=min(first_sam) if first_sam else None,
        last_reply_s=max(kept) if kept else None,
        tail_dropped=sorted(tail_dropped),
    )


def run_round(
    grounder: Grounder,
    segmenter: BoxSegmenter,
    query: str,
    jobs: Sequence[ViewJob],
    *,
    concurrency: int = 8,
    call_timeout_s: float = 60.0,
    deadline_s: float = 180.0,
    decide: Hook | None = None,
    extend: Hook | None = None,
    observe: Hook | None = None,
    tail: TailRule | None = None,
) -> RoundOutcome:
    """Ask ``grounder`` about every job's view and finish each answer as it arrives (see the module
    docstring). Works from inside a running event loop too (then in a worker thread)."""
    coro = _run(
        grounder,
        segmenter,
        query,
        list(jobs),
        concurrency=concurrency,
        call_timeout_s=call_timeout_s,
        deadline_s=deadline_s,
        decide=decide,
        extend=extend,
        observe=observe,
        tail=tail,
    )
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
