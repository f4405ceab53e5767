"""The import contract of ``make lint`` (``[tool.importlinter]`` in pyproject.toml) holds on the tree
and fails on each kind of planted violation: the core naming the simulation plugin, a layer importing
one above it, and a private module of another package."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.is_file(), reason="import-linter is not installed (dev extra)")


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the copy of src/realm under ``tree`` (it imports the copy, not the install)."""
    return subprocess.run(
        [str(LINT), "--no-cache", str(tree / "pyproject.toml")],
        cwd=tree,
        env={"PYTHONPATH": str(tree / "src"), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    shutil.copytree(
        ROOT / "src" / "realm", tmp_path / "src" / "realm", ignore=shutil.ignore_patterns("__pycache__")
    )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def test_the_tree_keeps_the_contract(tree: Path):
    r = _lint(tree)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize(
    ("module", "line", "broken"),
    [
        ("models/_types.py", "from realm.sim import SimulatedGrounder", "simulation plugin"),
        ("render/_api.py", "from realm.agent import QueryConfig", "layers below them"),
        ("edit/_remove.py", "from realm.agent._query import QueryEngine", "private modules"),
    ],
)
def test_a_planted_violation_fails(tree: Path, module: str, line: str, broken: str):
    path = tree / "src" / "realm" / module
    path.write_text(path.read_text() + f"\n\ndef _planted() -> None:\n    {line}  # noqa\n")
    r = _lint(tree)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "BROKEN" in r.stdout and broken in r.stdout.split("Broken contracts")[-1], r.stdout
