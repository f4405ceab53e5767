"""One spec syntax for every 2D model: grounders, segmenters, mask sources and the chat client.

Grammar (the part before the first ``:`` or ``://`` is matched case-insensitively; the rest is kept
exactly as written, so paths, model names and option values keep their case)::

    http(s)://HOST[:PORT][/PATH][#MODEL]    OpenAI-compatible chat-completions server
    qwen:DIR                                local Qwen2.5-VL transformers checkpoint
    qwen3:DIR                               local Qwen3-VL transformers checkpoint (boxes in 0-1000)
    sam:DIR                                 local SAM / SAM 2 transformers checkpoint
    sam3:DIR                                local SAM 3 checkpoint: box segmenter (its tracker), concept
                                            segmenter (text -> every instance), mask source
    KIND | KIND:REST                        any other kind a plugin registered
                                            (:mod:`realm.models._registry`), e.g. the simulated
                                            models' 'sim:p=0.3,seed=1' and 'sim-concept' (evaluation tools)
    builtin                                 the rule-based text parser of the edit commands (no model)
    DIR                                     anything else: a folder (a SAM checkpoint for segmenters,
                                            a mask folder for mask sources)

:func:`parse_spec` is the only parser (and :func:`key_values` the only one of 'KEY=VALUE,...' options,
here and wherever a command takes such options); the builders (``realm.models.build_grounder``,
``build_segmenter``, ``build_chat_client``, ``realm.field``'s mask sources) look its ``kind`` up in the
registry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from realm.errors import ConfigError
from realm.models import _registry

SpecKind = str
"""'http', 'path', 'builtin', or a registered kind ('qwen', 'sam', a plugin's)."""


@dataclass(frozen=True)
class ModelSpec:
    """A parsed model spec."""

    kind: SpecKind
    """Which family of model the spec names (see the module docstring)."""
    target: str
    """What follows the prefix: the URL (scheme included, '#MODEL' removed), the directory, or the
    simulated model's 'KEY=VALUE,...' options ('' when none)."""
    fragment: str = ""
    """The model name after '#' in an http(s) spec ('' when none)."""
    text: str = ""
    """The spec as given (stripped)."""

    @property
    def simulated(self) -> bool:
        """True when the kind is registered as an evaluation tool reading ground truth."""
        return _registry.simulated_kind(self.kind)


def parse_spec(spec: str | ModelSpec) -> ModelSpec:
    """Parse ``spec`` (see the module docstring); the builders reject kinds they cannot build."""
    if isinstance(spec, ModelSpec):
        return spec
    text = str(spec).strip()
    low = text.lower()
    if low.startswith(("http://", "https://")):
        url, _, fragment = text.partition("#")
        return ModelSpec("http", url, fragment.strip(), text)
    if low == "builtin":
        return ModelSpec("builtin", "", "", text)
    word, colon, rest = low.partition(":")
    # a one-letter word is a drive letter ('C:\\...'), not a kind
    if len(word) > 1 and _registry.is_kind_word(word) and word not in _registry.BUILTIN_KINDS:
        if _registry.bare_kind(word) if not colon else _registry.is_kind(word):
            return ModelSpec(word, text[len(word) + len(colon) :].strip(), "", text)
    return ModelSpec("path", text, "", text)


def is_simulated(spec_or_model: Any) -> bool:
    """True when ``spec_or_model`` (a spec string, a :class:`ModelSpec`, or a model object) is a
    SIMULATED model: an evaluation tool that reads ground truth (a spec of a kind registered as one, or
    a model whose ``simulated`` attribute says so; wrappers forward their inner model's)."""
    if isinstance(spec_or_model, str | ModelSpec):
        return parse_spec(spec_or_model).simulated
    return bool(getattr(spec_or_model, "simulated", False))


def spec_options(
    spec: str | ModelSpec, fields: dict[str, type], what: str, *, kind: str | None = None
) -> dict[str, Any]:
    """The typed ``KEY=VALUE`` options after the prefix of ``KIND[:KEY=VALUE,...]`` (``fields``: allowed
    key -> int, float or str; ``kind``: the kind the spec must have); :class:`ConfigError` naming the
    bad part."""
    ms = parse_spec(spec)
    if kind is not None and ms.kind != kind:
        raise ConfigError(f"{what} spec {ms.text!r}: must be '{kind}' or '{kind}:key=value,...'")
    if not ms.target:
        if ":" in ms.text:
            raise ConfigError(f"{what} spec {ms.text!r}: nothing after ':' (e.g. '{ms.kind}:key=value')")
        return {}
    return key_values(ms.target, fields, f"{what} spec {ms.text!r}")


def key_values(text: str, fields: dict[str, type], where: str) -> dict[str, Any]:
    """The typed options of ``text`` ('KEY=VALUE[,KEY=VALUE...]'; ``fields``: allowed key -> int, float
    or str); :class:`ConfigError` starting with ``where`` and naming the bad part."""
    out: dict[str, Any] = {}
    for part in text.split(","):
        k, eq, v = (s.strip() for s in part.partition("="))
        if not eq or not k or not v:
            raise ConfigError(f"{where}: {part.strip()!r} is not key=value")
        if k not in fields:
            raise ConfigError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(fields))})")
        if k in out:
            raise ConfigError(f"{where}: key {k!r} given twice")
        out[k] = _typed(where, k, v, fields[k])
    return out


def _typed(where: str, key: str, value: str, typ: type) -> Any:
    try:
        if typ is int:
            fv = float(value)
            if not fv.is_integer():
                raise ValueError(value)
            return int(fv)
        if typ is float:
            return float(value)
        return value
    except ValueError as e:
        raise ConfigError(f"{where}: {key}={value!r} is not a valid {typ.__name__}") from e
