"""Stage timings of a query: a dict of seconds filled by a context manager."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

ORACLE_KEY = "oracle_gt"
"""Timing of the ground-truth renders for simulated models (evaluation overhead, not realm's time)."""


class StageTimer:
    """Accumulates seconds per key in :attr:`seconds` with ``with timer.add(key): ...``.

    ``clock`` is a wall clock that first waits for queued GPU work (so stage timings are real).
    """

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.seconds: dict[str, float] = {}
        """Seconds per key ('mllm_*': grounder, 'sam_*': segmenter, 'ours_*': realm's own work)."""

    def book(self, key: str, seconds: float) -> None:
        """Add ``seconds`` to ``key``."""
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    @contextmanager
    def add(self, key: str, *, exclude: str | None = None) -> Iterator[None]:
        """Add the block's seconds to ``key``, less what the block added to ``exclude``."""
        before = self.seconds.get(exclude, 0.0) if exclude else 0.0
        t0 = self.clock()
        try:
            yield
        finally:
            spent = self.clock() - t0
            if exclude:
                spent -= self.seconds.get(exclude, 0.0) - before
            self.book(key, spent)

    def finish(self, total: float) -> dict[str, float]:
        """Set 'total' and the sums 'mllm_total', 'sam_total', 'ours_total'; returns :attr:`seconds`."""
        t = self.seconds
        t["total"] = total
        mllm = sum(v for k, v in t.items() if k.startswith("mllm_"))
        sam = sum(v for k, v in t.items() if k.startswith("sam_"))
        t["mllm_total"] = mllm
        t["sam_total"] = sam
        t["ours_total"] = total - mllm - sam - t.get(ORACLE_KEY, 0.0)
        return t
