"""What every long run shares (the accuracy suite, the dataset runs of ``realm eval`` / ``realm field
build``): results saved atomically with the fingerprint of what made them, resumed when the fingerprint
is the same, strict JSON, and the task bar.

* :func:`save_result` / :func:`load_result`: a result file is a JSON object holding ``"fingerprint"``
  (a JSON value naming every input that decides the result); a rerun reuses it only when the new
  fingerprint is equal, so an interrupted run resumes with what is still missing.
* :func:`finite`: NaN / inf -> None, so that results are strict JSON.
* :class:`TaskBar`: rich's progress bar (several tasks, ``log`` above it) or nothing.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from realm._util import write_json_atomic


def finite(obj: Any) -> Any:
    """``obj`` with NaN / inf floats as None (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def load_result(path: Path, fingerprint: Any) -> dict[str, Any] | None:
    """The saved JSON object at ``path`` when its ``"fingerprint"`` equals ``fingerprint`` (None: no
    file, unreadable, or made from other inputs)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) and doc.get("fingerprint") == fingerprint else None


def save_result(path: Path, fingerprint: Any, doc: dict[str, Any]) -> None:
    """Write ``doc`` with its ``"fingerprint"`` (first) to ``path`` atomically."""
    write_json_atomic(path, {"fingerprint": fingerprint, **doc})


class TaskBar:
    """rich progress (any number of tasks) or nothing; ``log`` prints above the bar."""

    def __init__(self, enabled: bool, console: Any):
        self.enabled, self.console = enabled, console
        self.bar: Any = None

    def __enter__(self) -> TaskBar:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            from realm._progress import Progress

            self.bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
            )
            self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def add(self, description: str, total: int | None) -> int:
        return self.bar.add_task(description, total=total) if self.bar is not None else 0

    def update(self, task: int, **kw: Any) -> None:
        if self.bar is not None:
            self.bar.update(task, **kw)

    def grow(self, task: int, n: int) -> None:
        """Add ``n`` to the task's total."""
        if self.bar is not None:
            self.bar.update(task, total=(self.bar.tasks[task].total or 0) + n)

    def completed(self, task: int) -> float:
        return self.bar.tasks[task].completed if self.bar is not None else 0.0

    def log(self, msg: str) -> None:
        if self.console is not None:
            self.console.print(msg, highlight=False, markup=False)
