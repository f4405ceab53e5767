"""Helpers of the hostile-input suite: run a realm command in-process and check that it failed
cleanly (exit code, one line naming the culprit, no traceback, nothing new in its output folder)."""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Ran:
    rc: int
    out: str
    err: str


def run_cli(argv: list[str]) -> Ran:
    """``realm.cli.main(argv)`` with stdout/stderr captured; a Python exception escaping it fails the test."""
    from realm.cli import main

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return Ran(rc, out.getvalue(), err.getvalue())


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")} if folder.exists() else set()


def assert_clean_failure(ran: Ran, command: str, *, expect: str, culprit: str) -> str:
    """rc 1, exactly one stderr line ``realm COMMAND: error: ...`` holding ``expect`` and ``culprit``."""
    lines = [ln for ln in ran.err.splitlines() if ln.strip()]
    assert ran.rc == 1, (ran.rc, ran.err[-2000:])
    assert "Traceback" not in ran.err + ran.out
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith(f"realm {command}: error: "), line
    assert expect.lower() in line.lower(), line
    assert culprit in line, line
    assert "\x1b" not in line
    return line
