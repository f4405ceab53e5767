"""Text queries per ground-truth object, read from a prompt file (like REALM's ``object_dict.json``).

Accepted JSON (an object at the top level, keyed by ground-truth object name), per object one of:

* ``"the red mug"`` -- one explicit query;
* ``["the red mug", "mug"]`` -- several explicit queries;
* ``{"explicit": "the red mug" | [...], "implicit": "what would I drink coffee from?" | [...]}``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from realm.errors import ConfigError

QueryKind = Literal["explicit", "implicit"]
QUERY_KINDS: tuple[QueryKind, ...] = ("explicit", "implicit")


@dataclass(frozen=True)
class Query:
    """One text query that means one ground-truth object."""

    text: str
    """The query as given to the grounder / agent."""
    kind: QueryKind = "explicit"
    """"explicit" (names the object) or "implicit" (asks for it by function or reasoning)."""

    def __post_init__(self) -> None:
        if self.kind not in QUERY_KINDS:
            raise ConfigError(f"query kind {self.kind!r} for {self.text!r}: expected one of {QUERY_KINDS}")
        if not isinstance(self.text, str) or not self.text.strip():
            raise ConfigError(f"query text must be a non-empty string, got {self.text!r}")


def default_prompts(objects: Iterable[str]) -> dict[str, list[Query]]:
    """Each object's own name as its single explicit query (LERF-Mask's object names are queries)."""
    return {o: [Query(o, "explicit")] for o in objects}


def _texts(value: Any, where: str) -> list[str]:
    """A string or a non-empty list of strings -> list of stripped strings."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(t, str) and t.strip() for t in items):
        raise ConfigError(f"{where}: expected a non-empty string or a non-empty list of them, got {value!r}")
    return [t.strip() for t in items]


def parse_prompts(data: Any, *, source: str = "<prompts>") -> dict[str, list[Query]]:
    """Parse prompt-file JSON data (see module doc) into object -> queries, explicit first."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a JSON object mapping object names to queries")
    out: dict[str, list[Query]] = {}
    for obj, value in data.items():
        where = f"{source}: object {obj!r}"
        if isinstance(value, dict):
            unknown = sorted(set(value) - set(QUERY_KINDS))
            if unknown or not value:
                raise ConfigError(f"{where}: keys must be among {QUERY_KINDS}, got {sorted(value)}")
            out[obj] = [
                Query(t, kind) for kind in QUERY_KINDS if kind in value for t in _texts(value[kind], where)
            ]
        else:
            out[obj] = [Query(t, "explicit") for t in _texts(value, where)]
    return out


def read_prompts(path: str | Path, objects: Iterable[str] | None = None) -> dict[str, list[Query]]:
    """Read a prompt file; with ``objects``, every object name in the file must be one of them.

    Objects of ``objects`` that the file does not mention get their own name as explicit query
    (:func:`default_prompts`). Raises :class:`ConfigError` (naming the file) on any problem.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: prompt file does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: unreadable prompt file ({type(e).__name__}: {e})") from None
    prompts = parse_prompts(data, source=str(path))
    if objects is None:
        return prompts
    objects = list(objects)
    for obj in prompts:
        if obj not in objects:
            raise ConfigError(f"{path}: prompt for unknown object {obj!r} (ground-truth objects: {objects})")
    return {o: prompts.get(o) or default_prompts([o])[o] for o in objects}
