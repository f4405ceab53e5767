"""Builders of every 2D model from one spec string (grammar: :mod:`realm.models._spec`), through the
registry (:mod:`realm.models._registry`: spec kind -> builder), where realm's own adapters register here:

- :func:`build_grounder`: ``http(s)://HOST[:PORT][/PATH][#MODEL]`` (OpenAIGrounder; the model is MODEL
  after '#', else ``model=``, else the one model the server lists at GET /models), ``qwen:DIR`` (local
  Qwen2.5-VL), ``qwen3:DIR`` (local Qwen3-VL), or a kind a plugin registered (e.g. the SIMULATED
  ``sim[:KEY=VALUE,...]``, which needs the scene's ground truth).
- :func:`build_segmenter`: ``sam:DIR`` or a SAM / SAM 2 folder (SamBoxSegmenter), ``sam3:DIR`` (SAM 3:
  box and concept prompts), or a plugin's kind (e.g. the SIMULATED ``sim[:KEY=VALUE,...]`` and
  ``sim-concept[:KEY=VALUE,...]``, which answers concept prompts too).
- :func:`build_chat_client`: ``http(s)://...[#MODEL]``: the OpenAI-compatible client (the same one that
  grounds) for text prompts.

Extra keyword options go to the backend. Anything else is a :class:`ConfigError` naming the spec and
the kinds that are registered.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from realm.errors import ConfigError, ModelError
from realm.models import _http
from realm.models._frames import BoxFrame, parse_frame
from realm.models._registry import BuildContext, Role, register_model, registration
from realm.models._registry import model_choices as _choices
from realm.models._spec import ModelSpec, parse_spec
from realm.models._types import BoxSegmenter, Grounder

if TYPE_CHECKING:
    from realm.models._openai import OpenAIGrounder

DISCOVER_TIMEOUT_S = 10.0
"""Limit of the whole GET /models call that finds the served model when none is named (seconds; the
body is capped at realm.models._http.MAX_BODY_BYTES)."""


def build_model(role: Role, spec: str | ModelSpec, ctx: BuildContext, **options: Any) -> Any:
    """The model of ``role`` that ``spec`` names, from the builder registered for its kind;
    :class:`ConfigError` naming the spec and the accepted forms when no builder is."""
    ms = parse_spec(spec)
    reg = registration(role, ms.kind)
    if reg is None:
        raise ConfigError(f"unknown {role} spec {ms.text!r}: expected {_choices(role)}")
    return reg.builder(ms, ctx, **options)


def build_grounder(
    spec: str | ModelSpec,
    *,
    model: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    frame: BoxFrame | str | None = None,
    scene_root: Any = None,
    **options: Any,
) -> Grounder:
    """The grounder ``spec`` names (see the module docstring). ``scene_root``: the scene folder a
    model bound to one scene reads (simulated grounders: its ground truth); real grounders ignore it.
    Other keyword options go to the model's builder."""
    ctx = BuildContext(model=model, api_key_env=api_key_env, frame=frame, scene_root=scene_root)
    return build_model("grounder", spec, ctx, **options)


def build_segmenter(
    spec: str | ModelSpec, *, device: str = "cpu", scene_root: Any = None, **options: Any
) -> BoxSegmenter:
    """The box segmenter ``spec`` names: ``sam:DIR`` or a SAM / SAM 2 folder, or a plugin's kind."""
    return build_model("segmenter", spec, BuildContext(device=device, scene_root=scene_root), **options)


def _http_grounder(ms: ModelSpec, ctx: BuildContext, **options: Any) -> Grounder:
    return _openai_client(ms, model=ctx.model, api_key_env=ctx.api_key_env, frame=ctx.frame, **options)


def _qwen_grounder(ms: ModelSpec, ctx: BuildContext, **options: Any) -> Grounder:
    """The local Qwen2.5-VL ('qwen:DIR') or Qwen3-VL ('qwen3:DIR'); each answers in one frame only."""
    from realm.models._qwen3_local import Qwen3VLGrounder
    from realm.models._qwen_local import QwenVLGrounder

    cls, own, example = {
        "qwen": (QwenVLGrounder, BoxFrame.QWEN25, "Qwen2.5-VL-7B"),
        "qwen3": (Qwen3VLGrounder, BoxFrame.NORM1000, "Qwen3-VL-8B"),
    }[ms.kind]
    if not ms.target:
        raise ConfigError(
            f"grounder spec {ms.text!r}: '{ms.kind}:' needs a model directory, e.g. {ms.kind}:/models/{example}"
        )
    if ctx.frame is not None and parse_frame(ctx.frame) is not own:
        name = example.rsplit("-", 1)[0]
        raise ConfigError(
            f"grounder spec {ms.text!r}: a local {name} answers in the {own} frame, not {ctx.frame!r}"
        )
    return cls(ms.target, **options)


def _sam_segmenter(ms: ModelSpec, ctx: BuildContext, **options: Any) -> BoxSegmenter:
    if not ms.target:
        raise ConfigError(f"segmenter spec {ms.text!r}: 'sam:' needs a model directory, e.g. sam:/models/sam")
    from realm.models._sam import SamBoxSegmenter

    return SamBoxSegmenter(ms.target, device=ctx.device, **options)


def _sam3_segmenter(ms: ModelSpec, ctx: BuildContext, **options: Any) -> BoxSegmenter:
    if not ms.target:
        raise ConfigError(
            f"segmenter spec {ms.text!r}: 'sam3:' needs a model directory, e.g. sam3:/models/sam3"
        )
    from realm.models._sam3 import Sam3Segmenter

    return Sam3Segmenter(ms.target, device=ctx.device, **options)


# realm's own adapters; a new one is one more line here (or a plugin's register_model call)
register_model("grounder", "http", _http_grounder, syntax="http(s)://HOST[:PORT][/PATH][#MODEL]")
register_model("grounder", "qwen", _qwen_grounder, syntax="qwen:DIR")
register_model("grounder", "qwen3", _qwen_grounder, syntax="qwen3:DIR")
register_model("segmenter", "sam", _sam_segmenter, syntax="sam:DIR")
register_model("segmenter", "sam3", _sam3_segmenter, syntax="sam3:DIR")
register_model("segmenter", "path", _sam_segmenter, syntax="a SAM folder")


def build_chat_client(
    spec: str | ModelSpec, *, model: str | None = None, api_key_env: str = "OPENAI_API_KEY", **options: Any
) -> OpenAIGrounder:
    """The OpenAI-compatible client of ``http(s)://HOST[:PORT][/PATH][#MODEL]`` for text prompts
    (:meth:`OpenAIGrounder.complete`): the same timeouts, retries, secret handling as grounding."""
    ms = parse_spec(spec)
    if ms.kind != "http":
        raise ConfigError(f"chat client spec {ms.text!r}: expected http(s)://HOST[:PORT][/PATH][#MODEL]")
    return _openai_client(ms, model=model, api_key_env=api_key_env, **options)


def _openai_client(ms: ModelSpec, *, model: str | None, api_key_env: str, **options: Any) -> OpenAIGrounder:
    from realm.models._openai import OpenAIGrounder

    name = (
        ms.fragment or (model.strip() if model else "") or discover_model(ms.target, api_key_env=api_key_env)
    )
    return OpenAIGrounder(ms.target, name, api_key_env=api_key_env, **options)


def discover_model(base_url: str, *, api_key_env: str = "OPENAI_API_KEY") -> str:
    """The one model an OpenAI-compatible server lists at GET /models; :class:`ConfigError` if not exactly one."""
    from realm.models._openai import models_url, safe_url

    url = models_url(base_url)
    key = _http.api_key_from_env(api_key_env)
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    where = safe_url(str(url))
    try:
        resp = _http.fetch("GET", url, headers=headers, deadline_s=DISCOVER_TIMEOUT_S)
        if resp.status in (401, 403):
            state = "is set" if key else "is not set"
            raise ModelError(f"{where} refused authentication (HTTP {resp.status}); ${api_key_env} {state}")
        if resp.status != 200:
            raise ConfigError(
                f"{where} answered HTTP {resp.status} to GET /models; name a model with model= or URL#MODEL"
            )
        ids = [str(m["id"]) for m in json.loads(resp.body)["data"] if isinstance(m, dict) and m.get("id")]
    except _http.HttpFailure as e:
        if e.kind == "connect":
            raise ModelError(
                f"cannot reach model server at {where} to find its model (pass model= or URL#MODEL)"
            ) from None
        raise ModelError(
            f"{where} failed to list its models: {e}; name one with model= or URL#MODEL"
        ) from None
    except (ValueError, KeyError, TypeError, RecursionError):
        raise ConfigError(f"{where} does not list its models; name one with model= or URL#MODEL") from None
    if len(ids) != 1:
        listed = _http.clean(", ".join(ids[:8]) or "none", [key])
        raise ConfigError(f"{where} serves {len(ids)} models ({listed}); name one with model= or URL#MODEL")
    if key and key in ids[0]:
        raise ConfigError(
            f"{where} lists a model id holding the API key; name the model with model= or URL#MODEL"
        )
    return ids[0]
