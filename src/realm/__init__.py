"""realm: open-world 3D reasoning segmentation and editing on 3D Gaussian Splatting scenes.

The public surface is small and re-exported here (``__all__``; README.md, "Python"); everything else
lives in private ``_modules``. On a synthetic scene ``room`` (``realm synth room``) with the SIMULATED
models (evaluation tools reading its ground truth; real ones are ``grounder="http://HOST:PORT/v1#MODEL"``
and ``segmenter="sam:DIR"``, masks ``"sam:DIR"``)::

    import realm

    scene = realm.load_scene("room")
    field = realm.build_field(scene, masks="sim", out="room_field")
    agent = realm.Agent(scene, field, grounder="sim:p=0.1", segmenter="sim")
    result = agent.query("the green apple")
    edited = realm.edit.remove(agent.scene, result)

(run as written by ``tests/cli/test_readme_python.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from realm.errors import RealmError
from realm.scene import Cameras, GaussianScene, LoadedScene, load_scene

if TYPE_CHECKING:
    from realm import edit
    from realm._api import build_field
    from realm.agent import Agent, QueryConfig, QueryResult

__version__ = "0.1.0"

__all__ = [
    "Agent",
    "Cameras",
    "GaussianScene",
    "LoadedScene",
    "QueryConfig",
    "QueryResult",
    "RealmError",
    "__version__",
    "build_field",
    "edit",
    "load_scene",
]

_LAZY = {
    "Agent": ("realm.agent", "Agent"),
    "QueryConfig": ("realm.agent", "QueryConfig"),
    "QueryResult": ("realm.agent", "QueryResult"),
    "build_field": ("realm._api", "build_field"),
}


def __getattr__(name: str) -> Any:
    """The agent, the field builder and ``realm.edit``, imported on first use (they pull in the renderer)."""
    import importlib

    if name == "edit":
        return importlib.import_module("realm.edit")
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'realm' has no attribute {name!r}")
