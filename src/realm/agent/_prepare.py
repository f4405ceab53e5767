"""The next stage's inputs, prepared in one worker thread while the current MLLM round is in flight.

A query's stages wait for MLLM rounds; between two rounds realm renders the next round's views (and
before the refinement, its inputs). :class:`StagePrep` lets a round start that work early, as a guess:
``start(key, fn)`` runs ``fn`` in the query's one preparation thread (all speculative renders of a query
go through it, so device work never runs in two threads at once), and when the stage comes,
``run(key, fn)`` returns the started result for ``key`` (waiting for it if it still runs) or, when the
guess was wrong or never made, runs ``fn`` there and then. A wrong guess is discarded, never used: a
stage's result is ``fn()``'s whatever was guessed, so a query's result is the same with or without
preparation (``fn`` must be a pure function of its key: same key, same result).

Seconds: the caller times ``run`` (the stage's time on the critical path: waiting for the prepared work,
or doing it); :attr:`seconds` holds the preparation thread's own seconds of guesses, 'prep_used' (a
stage took them) and 'prep_discarded' (wrong guesses), off the critical path as far as a round hid them.
"""

from __future__ import annotations

import concurrent.futures
import contextvars
import time
from collections.abc import Callable
from typing import Any

PrepKey = tuple
"""A piece of work's key: (stage, ...), e.g. ("local", target id)."""


class StagePrep:
    """Keyed work in one worker thread (``enabled=False``: :meth:`start` does nothing and :meth:`run`
    calls ``fn`` inline). Use as a context manager, or call :meth:`close`."""

    def __init__(self, *, enabled: bool = True, clock: Callable[[], float] = time.perf_counter):
        self.enabled = enabled
        self.clock = clock
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._jobs: dict[PrepKey, concurrent.futures.Future] = {}
        self.seconds: dict[str, float] = {}
        """'prep_used' / 'prep_discarded': the preparation thread's seconds of taken / discarded guesses."""
        self._taken: set[PrepKey] = set()
        self.started: list[PrepKey] = []
        """Keys started, in order (a key is started once)."""
        self.hits: list[PrepKey] = []
        """Keys a stage took from the preparation thread."""

    def _timed(self, fn: Callable[[], Any]) -> Callable[[], tuple[Any, float]]:
        def job() -> tuple[Any, float]:
            t0 = self.clock()
            out = fn()
            return out, self.clock() - t0

        ctx = contextvars.copy_context()
        return lambda: ctx.run(job)

    def _submit(self, key: PrepKey, fn: Callable[[], Any]) -> concurrent.futures.Future:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="realm-prepare")
        fut = self._pool.submit(self._timed(fn))
        self._jobs[key] = fut
        self.started.append(key)
        return fut

    def start(self, key: PrepKey, fn: Callable[[], Any], *, supersedes: Callable[[PrepKey], bool]) -> None:
        """Start ``fn`` for ``key`` unless already started (or taken by a stage); queued (not yet running)
        work whose key ``supersedes(other)`` says this guess replaces is cancelled."""
        if not self.enabled or key in self._jobs or key in self._taken:
            return
        for other, fut in list(self._jobs.items()):
            if supersedes(other) and fut.cancel():
                del self._jobs[other]
        self._submit(key, fn)

    def run(self, key: PrepKey, fn: Callable[[], Any]) -> Any:
        """The result of ``fn`` for ``key``: the prepared one (waiting for it), else ``fn()`` computed in
        the preparation thread now (queued guesses for other keys are cancelled first)."""
        if not self.enabled:
            return fn()
        fut = self._jobs.get(key)
        hit = fut is not None
        if fut is None:
            for other, f in list(self._jobs.items()):
                if f.cancel():
                    del self._jobs[other]
            fut = self._submit(key, fn)
        out, spent = fut.result()
        del self._jobs[key]
        self._taken.add(key)
        if hit:  # a guess's work (hidden behind the round as far as it finished before this call)
            self.hits.append(key)
            self._book("prep_used", spent)
        return out

    def _book(self, key: str, seconds: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def close(self) -> None:
        """Cancel what has not started, wait for what runs (discarded), stop the thread."""
        for fut in self._jobs.values():
            fut.cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for fut in self._jobs.values():
            if not fut.cancelled() and fut.exception() is None:
                self._book("prep_discarded", fut.result()[1])
        self._jobs.clear()

    def __enter__(self) -> StagePrep:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
