"""realm._progress: progress bars that report into a log file (no terminal) as plain lines."""

from __future__ import annotations

import io

from rich.console import Console
from rich.progress import MofNCompleteColumn, TextColumn

from realm._progress import Progress, track


def _log_console() -> tuple[Console, io.StringIO]:
    out = io.StringIO()
    return Console(file=out, force_terminal=False, width=100), out


def test_a_bar_writes_plain_lines_where_the_output_is_no_terminal():
    console, out = _log_console()
    with Progress(
        TextColumn("{task.description}"),
        MofNCompleteColumn(),
        TextColumn("{task.fields[stats]}"),
        console=console,
        log_every_s=0.0,
    ) as bar:
        task = bar.add_task("train", total=4, stats="")
        for i in range(4):
            bar.update(task, completed=i + 1, stats=f"loss {0.5 / (i + 1):.3f}")
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    # one line per unfinished update (1/4, 2/4, 3/4), then the final row when the bar stops
    assert [ln.split()[:2] for ln in lines] == [
        ["train", "1/4"],
        ["train", "2/4"],
        ["train", "3/4"],
        ["train", "4/4"],
    ]
    assert "loss 0.250" in lines[1]


def test_lines_are_rate_limited_and_a_disabled_bar_writes_nothing():
    console, out = _log_console()
    with Progress(
        TextColumn("{task.description}"), MofNCompleteColumn(), console=console, log_every_s=3600
    ) as bar:
        task = bar.add_task("render", total=50)
        for _ in range(50):
            bar.advance(task)
    assert [ln.split()[:2] for ln in out.getvalue().splitlines() if ln.strip()] == [["render", "50/50"]]
    console, out = _log_console()
    with Progress(TextColumn("{task.description}"), console=console, disable=True, log_every_s=0.0) as bar:
        task = bar.add_task("quiet", total=3)
        for _ in range(3):
            bar.advance(task)
    assert out.getvalue() == ""
    assert list(track(range(5), description="items", disable=True)) == [0, 1, 2, 3, 4]
