"""Deprecated: ``open_session`` / ``run_query``, kept for callers written before :class:`realm.Agent`."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from realm.agent._agent import Agent
from realm.agent._query import QueryResult

Session = Agent
"""Deprecated name of :class:`Agent` (it has the old ``engine``, ``grounder``, ``segmenter``, ``root``,
``simulated`` and ``test_cameras`` attributes)."""


def open_session(
    path: str | Path, field_path: str | Path, *, mllm: str = "sim", sam: str | None = None, **options: Any
) -> Agent:
    """Deprecated: ``realm.Agent(path, field_path, grounder=mllm, segmenter=sam, **options)``
    (options: ``model``, ``api_key_env``, ``cfg``, ``device``, ``backend``)."""
    warnings.warn("open_session is deprecated; use realm.Agent", DeprecationWarning, stacklevel=2)
    return Agent(path, field_path, grounder=mllm, segmenter=sam, **options)


def run_query(
    scene_path: str | Path,
    query: str,
    *,
    field: str | Path,
    mllm: str = "sim",
    sam: str | None = None,
    **options: Any,
) -> QueryResult:
    """One-shot: ``realm.Agent(scene_path, field, grounder=mllm, segmenter=sam, **options).query(query)``."""
    return Agent(scene_path, field, grounder=mllm, segmenter=sam, **options).query(query)
