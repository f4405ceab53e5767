"""Progress bars that also report where nobody watches a terminal (a log file, CI, a cluster job).

rich's live bar redraws in place on a terminal; on any other output it draws nothing until it stops,
so ``realm train ... > train.log`` would stay empty for the whole run. :class:`Progress` is rich's
``Progress`` (same columns, same API) that, when its console is not a terminal, prints each task's row
as a plain line every ``log_every_s`` seconds instead. Every long-running stage of realm makes its bar
here (:func:`track` for a plain loop).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

import rich.progress
from rich.progress import TaskID

T = TypeVar("T")

LOG_EVERY_S = 30.0
"""Seconds between two plain lines of one task where the output is not a terminal."""


class Progress(rich.progress.Progress):
    """rich's ``Progress``; where the console is not a terminal, a plain line per task every
    ``log_every_s`` seconds (keyword-only; the other arguments are rich's)."""

    def __init__(self, *columns: Any, log_every_s: float = LOG_EVERY_S, **kwargs: Any) -> None:
        super().__init__(*columns, **kwargs)
        self._log_every_s = float(log_every_s)
        self._as_lines = not self.disable and not self.console.is_terminal
        self._logged: dict[TaskID, float] = {}

    def add_task(self, *args: Any, **kwargs: Any) -> TaskID:
        task_id = super().add_task(*args, **kwargs)
        self._logged[task_id] = time.monotonic()
        return task_id

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        self._maybe_log(task_id)

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._maybe_log(task_id)

    def _maybe_log(self, task_id: TaskID) -> None:
        if not self._as_lines:
            return
        now = time.monotonic()
        if now - self._logged.get(task_id, now) < self._log_every_s:
            return
        self._logged[task_id] = now
        task = next((t for t in self.tasks if t.id == task_id), None)
        if task is not None and not task.finished:  # the final row is printed when the bar stops
            self.console.print(self.make_tasks_table([task]))


def track(
    sequence: Iterable[T],
    *,
    description: str = "working",
    total: float | None = None,
    disable: bool = False,
    log_every_s: float = LOG_EVERY_S,
) -> Iterator[T]:
    """rich's ``track`` on :class:`Progress`: the items of ``sequence`` with a bar (plain lines where
    the output is not a terminal)."""
    columns = (
        rich.progress.TextColumn("{task.description}"),
        rich.progress.BarColumn(),
        rich.progress.MofNCompleteColumn(),
        rich.progress.TimeRemainingColumn(),
    )
    with Progress(*columns, disable=disable, log_every_s=log_every_s) as bar:
        yield from bar.track(sequence, total=total, description=description)
