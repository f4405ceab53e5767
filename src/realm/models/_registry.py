"""Which builder makes a model of each spec kind: the one table every model builder dispatches on.

As segment-anything's ``sam_model_registry`` maps a name to the function that builds that model, this
maps (role, spec kind) to a builder. A role is what the model is for: ``"grounder"`` (sentence -> box),
``"segmenter"`` (box -> mask) or ``"masks"`` (a mask source of ``realm field build``). The spec kind is
the prefix of the spec (:mod:`realm.models._spec`: ``qwen:DIR`` is kind ``qwen``, ``http(s)://...`` is
``http``, a bare folder is ``path``). A builder is called as ``builder(spec, ctx, **options)`` with the
parsed :class:`~realm.models.ModelSpec`, a :class:`BuildContext` and the caller's extra options.

realm's own adapters register themselves when their builder modules are imported
(``models/_factory.py``, ``field/_sources.py``). Anything else plugs in from above with one line::

    register_model("grounder", "qwen3", build_qwen3, syntax="qwen3:DIR")

called either by the plugin's code, or by a function named in the Python entry-point group
``realm.models`` (``[project.entry-points."realm.models"]`` in its ``pyproject.toml``; the function takes
no arguments and calls :func:`register_model`). Entry points are loaded once, the first time a spec
names a kind that nobody registered yet. A kind registered with ``simulated=True`` is an evaluation
tool reading ground truth (:attr:`ModelSpec.simulated`); the models it builds say so with their own
``simulated`` attribute.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

Role = Literal["grounder", "segmenter", "masks"]
ROLES: tuple[Role, ...] = ("grounder", "segmenter", "masks")
ENTRY_POINT_GROUP = "realm.models"
"""The entry-point group of model plugins."""

BUILTIN_KINDS = ("http", "path", "builtin")
"""Kinds the spec parser knows by their form rather than a prefix."""


@dataclass(frozen=True)
class BuildContext:
    """What a builder may need beyond the spec: the caller's model options and, for models bound to one
    scene (simulated ones, mask sources), the scene."""

    model: str | None = None
    """Model name of a served grounder (http specs without '#MODEL')."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding a served model's API key."""
    frame: Any = None
    """Box frame of a grounder's answers (:class:`~realm.models.BoxFrame` or its name; None: the model's)."""
    device: str = "cpu"
    """Torch device of local models."""
    scene_root: Any = None
    """The scene folder (a ``Path``) the model is bound to, when there is one."""
    cameras: Any = None
    """The training :class:`~realm.scene.Cameras` a mask source covers ('masks' role only)."""
    progress: bool = True
    """Whether long work may show a progress bar."""


Builder = Callable[..., Any]
"""``builder(spec: ModelSpec, ctx: BuildContext, **options) -> model``."""


@dataclass(frozen=True)
class Registration:
    """One entry of the registry."""

    builder: Builder
    syntax: str
    """The spec form, as error messages list it (e.g. 'qwen:DIR')."""
    simulated: bool = False
    """True for evaluation tools that read ground truth."""


_TABLE: dict[Role, dict[str, Registration]] = {r: {} for r in ROLES}
_plugins_loaded = False
_builtins_loaded = False


def _builtins() -> None:
    """Import the modules registering realm's own grounders and segmenters (once)."""
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        import realm.models._factory  # noqa: F401  (registers on import)


def is_kind_word(word: str) -> bool:
    """True when ``word`` has the form of a spec kind: an identifier, or identifiers joined by '-'
    ('sim-concept')."""
    return bool(word) and all(part.isidentifier() for part in word.split("-"))


def register_model(role: Role, kind: str, builder: Builder, *, syntax: str, simulated: bool = False) -> None:
    """Register ``builder`` for specs of ``kind`` in ``role`` (see the module docstring); registering a
    kind again replaces its builder."""
    if role not in _TABLE:
        raise ValueError(f"unknown model role {role!r}: expected one of {', '.join(ROLES)}")
    key = kind.lower()
    if not is_kind_word(key):
        raise ValueError(f"model kind {kind!r} must be a word (letters, digits, '_', '-' inside)")
    _TABLE[role][key] = Registration(builder, syntax, simulated)


def registration(role: Role, kind: str) -> Registration | None:
    """The registration of ``kind`` in ``role`` (the plugins are loaded first if it has none)."""
    _builtins()
    found = _TABLE[role].get(kind)
    if found is None and load_plugins():
        found = _TABLE[role].get(kind)
    return found


def is_kind(kind: str) -> bool:
    """True when some role has a builder for ``kind`` (loading the plugins first if none has)."""
    _builtins()
    if any(kind in t for t in _TABLE.values()):
        return True
    return load_plugins() and any(kind in t for t in _TABLE.values())


def bare_kind(kind: str) -> bool:
    """True when ``kind`` may stand alone, without ':' (its syntax is 'KIND' or 'KIND[...]')."""
    return is_kind(kind) and any(
        t[kind].syntax == kind or t[kind].syntax.startswith(kind + "[") for t in _TABLE.values() if kind in t
    )


def simulated_kind(kind: str) -> bool:
    """True when ``kind`` is registered as an evaluation tool in any role."""
    is_kind(kind)
    return any(t[kind].simulated for t in _TABLE.values() if kind in t)


def model_choices(role: Role) -> str:
    """The spec forms ``role`` accepts, for one-line errors ('A, B or C')."""
    _builtins()
    load_plugins()
    forms = [r.syntax for r in _TABLE[role].values()]
    return forms[0] if len(forms) == 1 else ", ".join(forms[:-1]) + " or " + forms[-1]


def load_plugins() -> bool:
    """Call every ``realm.models`` entry point once; True when this call loaded them (a later lookup
    may then find more)."""
    global _plugins_loaded
    if _plugins_loaded:
        return False
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        hook = ep.load()
        if callable(hook):
            hook()
    return True


GroundTruthProvider = Callable[..., Any]
"""``provider(root: Path, scene: GaussianScene, *, backend: str) -> GroundTruthSource``: renders the true
instance ids of any view of the scene at ``root`` (for simulated models only)."""

_GROUND_TRUTH: list[GroundTruthProvider] = []


def register_ground_truth(provider: GroundTruthProvider) -> None:
    """Register the provider of the ground truth that simulated models read (a plugin's; the last one
    registered answers)."""
    if provider not in _GROUND_TRUTH:
        _GROUND_TRUTH.append(provider)


def scene_ground_truth(root: Any, scene: Any, *, backend: str = "auto") -> Any:
    """The ground truth of the scene at ``root`` for simulated models, from the registered provider;
    ``ConfigError`` when no plugin provides one."""
    from realm.errors import ConfigError

    if not _GROUND_TRUTH:
        load_plugins()
    if not _GROUND_TRUTH:
        raise ConfigError(f"{root}: simulated models need ground truth, and no plugin provides it")
    return _GROUND_TRUTH[-1](root, scene, backend=backend)
