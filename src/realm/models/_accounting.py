"""What one query cost in model calls: MLLM calls, sequential rounds, images sent, tokens, SAM calls,
wall time per stage.

A :class:`QueryAccounting` collects :class:`ModelCall` records from any thread. Adapters record into the
accounting that is *active* in their context (:func:`active_accounting`, a :mod:`contextvars` variable),
so no adapter signature changes: the caller wraps a query in ``with acc.activate():`` and its stages in
``with acc.stage("global"):``; :class:`~realm.models.OpenAIGrounder` then records every view it answers
(image size as sent, encoded bytes, ``usage`` tokens when the server reports them). Context variables
follow ``asyncio`` tasks and ``asyncio.to_thread``; code that hands work to a thread pool itself must
submit ``contextvars.copy_context().run`` (as :meth:`OpenAIGrounder.ground` does).

Adapters that record their own calls say so with a class attribute ``records_calls = True``
(:class:`~realm.models.OpenAIGrounder`, :class:`~realm.models.SamBoxSegmenter`, and the latency
wrappers of the simulation plugin); for any other model the
caller records the call itself with :func:`record_call`.

Rounds are derived from the calls' times, not declared: each MLLM call covers ``[issued_s, done_s]``
(issued = when the caller asked for it, before any client-side queueing), and the calls whose
intervals overlap, directly or through other calls, form one *sequential round*. A stage that sends
24 views through 8 slots is one round (the queued calls were issued while the others were in flight);
a stage that waits for the replies of the previous one is a new round.
"""

from __future__ import annotations

import contextvars
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

CallKind = Literal["mllm", "sam"]

_ACTIVE: contextvars.ContextVar[QueryAccounting | None] = contextvars.ContextVar(
    "realm_accounting", default=None
)
_STAGE: contextvars.ContextVar[str] = contextvars.ContextVar("realm_accounting_stage", default="")


@dataclass(frozen=True)
class ModelCall:
    """One call of a 2D model (an MLLM grounding request or a SAM box prompt)."""

    kind: CallKind
    """"mllm" (a grounding request, retries included) or "sam" (one box prompt)."""
    stage: str
    """The stage active when the call was issued ("" outside any stage)."""
    issued_s: float
    """When the caller asked for it, seconds since the accounting started."""
    done_s: float
    """When its answer (or failure) came back, seconds since the accounting started."""
    ok: bool = True
    """False when the call ended without a usable reply (transport failure, timeout, HTTP error)."""
    image_wh: tuple[int, int] | None = None
    """(width, height) of the image as sent to the model (after resizing to the model's budget)."""
    orig_wh: tuple[int, int] | None = None
    """(width, height) of the image the caller gave."""
    image_bytes: int | None = None
    """Encoded size of the image as sent (bytes; None when not encoded, e.g. a local model)."""
    prompt_tokens: int | None = None
    """Prompt tokens the server reported in ``usage`` (None when it reported none)."""
    completion_tokens: int | None = None
    """Completion tokens the server reported in ``usage`` (None when it reported none)."""
    attempts: int = 1
    """HTTP attempts (1 + retries)."""
    cancelled: bool = False
    """The caller dropped the call before its answer came (e.g. a round deadline); it may or may not
    have reached the server. ``done_s`` is when it was dropped."""

    @property
    def seconds(self) -> float:
        """Wall seconds from issue to answer (client-side queueing included)."""
        return self.done_s - self.issued_s


@dataclass
class StageTime:
    """Wall time of one stage (summed when a stage is entered several times)."""

    wall_s: float = 0.0
    """Seconds inside ``QueryAccounting.stage(name)``, model time included."""
    entered: int = 0
    """How often the stage was entered."""


class QueryAccounting:
    """Thread-safe record of one query's model calls and stage times (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._t0 = time.perf_counter()
        self.calls: list[ModelCall] = []
        """Every recorded call, in recording order."""
        self.stages: dict[str, StageTime] = {}
        """Stage name -> wall time, in first-entry order."""

    # ---------------------------------------------------------------- recording
    def now(self) -> float:
        """Seconds since this accounting started (the clock of :class:`ModelCall`)."""
        return time.perf_counter() - self._t0

    def since_start(self, perf_counter_s: float) -> float:
        """A ``time.perf_counter()`` reading on this accounting's clock."""
        return perf_counter_s - self._t0

    def add(self, call: ModelCall) -> None:
        """Record ``call`` (any thread)."""
        with self._lock:
            self.calls.append(call)

    def record(self, kind: CallKind, *, issued: float, done: float | None = None, **fields: Any) -> ModelCall:
        """Record a call from ``time.perf_counter()`` readings (``done`` defaults to now); the stage is the
        caller's current one unless ``stage=`` is given. Other keywords are :class:`ModelCall` fields."""
        done = time.perf_counter() if done is None else done
        stage = fields.pop("stage", _STAGE.get())
        call = ModelCall(kind, stage, self.since_start(issued), self.since_start(done), **fields)
        self.add(call)
        return call

    @contextmanager
    def activate(self) -> Iterator[QueryAccounting]:
        """Make this the accounting adapters record into, in this context (and tasks started from it)."""
        token = _ACTIVE.set(self)
        try:
            yield self
        finally:
            _ACTIVE.reset(token)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as stage ``name``; calls issued inside are booked to it. Activates ``self``."""
        token_a, token_s = _ACTIVE.set(self), _STAGE.set(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            _STAGE.reset(token_s)
            _ACTIVE.reset(token_a)
            with self._lock:
                st = self.stages.setdefault(name, StageTime())
                st.wall_s += dt
                st.entered += 1

    # ---------------------------------------------------------------- reading
    def of_kind(self, kind: CallKind) -> list[ModelCall]:
        with self._lock:
            return [c for c in self.calls if c.kind == kind]

    @property
    def mllm_calls(self) -> int:
        return len(self.of_kind("mllm"))

    @property
    def sam_calls(self) -> int:
        return len(self.of_kind("sam"))

    @property
    def rounds(self) -> int:
        """Sequential MLLM rounds: groups of calls whose ``[issued, done]`` intervals overlap."""
        return len(call_rounds(self.of_kind("mllm")))

    def summary(self) -> dict[str, Any]:
        """JSON-ready totals: calls, rounds, images and pixels sent, tokens, per-stage seconds."""
        mllm, sam = self.of_kind("mllm"), self.of_kind("sam")
        rounds = call_rounds(mllm)
        sizes = [c.image_wh for c in mllm if c.image_wh is not None]
        pt = [c.prompt_tokens for c in mllm if c.prompt_tokens is not None]
        ct = [c.completion_tokens for c in mllm if c.completion_tokens is not None]
        with self._lock:
            stage_names = list(self.stages)
            walls = {n: (s.wall_s, s.entered) for n, s in self.stages.items()}
        for c in mllm + sam:
            if c.stage and c.stage not in walls:
                stage_names.append(c.stage)
                walls[c.stage] = (0.0, 0)
        stages = {}
        for name in stage_names:
            stages[name] = {
                "wall_s": round(walls[name][0], 4),
                "mllm_calls": sum(c.stage == name for c in mllm),
                "mllm_s": round(sum(c.seconds for c in mllm if c.stage == name), 4),
                "sam_calls": sum(c.stage == name for c in sam),
                "sam_s": round(sum(c.seconds for c in sam if c.stage == name), 4),
            }
        return {
            "mllm_calls": len(mllm),
            "mllm_failed": sum(not c.ok and not c.cancelled for c in mllm),
            "mllm_cancelled": sum(c.cancelled for c in mllm),
            "mllm_rounds": len(rounds),
            "mllm_round_s": [round(max(c.done_s for c in r) - r[0].issued_s, 4) for r in rounds],
            "images": len(sizes),
            "image_sizes": sorted({f"{w}x{h}" for w, h in sizes}),
            "image_pixels": sum(w * h for w, h in sizes),
            "image_bytes": sum(c.image_bytes or 0 for c in mllm),
            "prompt_tokens": sum(pt) if pt else None,
            "completion_tokens": sum(ct) if ct else None,
            "sam_calls": len(sam),
            "stages": stages,
        }


def call_rounds(calls: list[ModelCall]) -> list[list[ModelCall]]:
    """``calls`` grouped into sequential rounds (overlapping ``[issued_s, done_s]`` chains), in time order."""
    out: list[list[ModelCall]] = []
    end = float("-inf")
    for c in sorted(calls, key=lambda c: (c.issued_s, c.done_s)):
        if out and c.issued_s <= end:
            out[-1].append(c)
            end = max(end, c.done_s)
        else:
            out.append([c])
            end = c.done_s
    return out


def active_accounting() -> QueryAccounting | None:
    """The accounting active in this context, or None (then adapters record nothing)."""
    return _ACTIVE.get()


def current_stage() -> str:
    """The stage active in this context ("" outside any)."""
    return _STAGE.get()


def book_stage(name: str) -> None:
    """Book the calls issued from here on in this context to stage ``name`` (for a task or thread that has
    its own context, e.g. one view of a round asked for another stage; no stage time is recorded)."""
    _STAGE.set(name)


def record_call(kind: CallKind, *, issued: float, done: float | None = None, **fields: Any) -> None:
    """Record a call into the active accounting, if any (what adapters call; see :meth:`QueryAccounting.record`)."""
    acc = _ACTIVE.get()
    if acc is not None:
        acc.record(kind, issued=issued, done=done, **fields)
