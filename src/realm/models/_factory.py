"""Builders of every 2D model from one spec string (grammar: :mod:`realm.models._spec`).

- :func:`build_grounder`: ``http(s)://HOST[:PORT][/PATH][#MODEL]`` (OpenAIGrounder; the model is MODEL
  after '#', else ``model=``, else the one model the server lists at GET /models), ``qwen:DIR`` (local
  Qwen2.5-VL), ``qwen3:DIR`` (local Qwen3-VL), ``sim[:KEY=VALUE,...]`` (SIMULATED grounder; needs the
  scene's ground truth).
- :func:`build_segmenter`: ``sam:DIR`` or a SAM / SAM 2 folder (SamBoxSegmenter), ``sam3:DIR`` (SAM 3:
  box and concept prompts), ``sim[:KEY=VALUE,...]`` (SIMULATED segmenter), ``sim-concept[:KEY=VALUE,...]``
  (SIMULATED segmenter that answers concept prompts too).
- :func:`build_chat_client`: ``http(s)://...[#MODEL]``: the OpenAI-compatible client (the same one that
  grounds) for text prompts.

Extra keyword options go to the backend. Anything else is a :class:`ConfigError` naming the spec.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from realm.errors import ConfigError, ModelError
from realm.models import _http
from realm.models._frames import BoxFrame, parse_frame
from realm.models._spec import ModelSpec, parse_spec
from realm.models._types import BoxSegmenter, Grounder

if TYPE_CHECKING:
    from realm.models._openai import OpenAIGrounder
    from realm.sim import GroundTruth

DISCOVER_TIMEOUT_S = 10.0
"""Limit of the whole GET /models call that finds the served model when none is named (seconds; the
body is capped at realm.models._http.MAX_BODY_BYTES)."""


def build_grounder(
    spec: str | ModelSpec,
    *,
    model: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    frame: BoxFrame | str | None = None,
    ground_truth: GroundTruth | None = None,
    **options: Any,
) -> Grounder:
    """The grounder ``spec`` names (see the module docstring). ``ground_truth``: the synthetic scene's
    (instances and prompts), which a simulated grounder is bound to (``instances=`` and ``prompts=``
    may be given instead); real grounders never see it."""
    ms = parse_spec(spec)
    if ms.kind == "http":
        return _openai_client(ms, model=model, api_key_env=api_key_env, frame=frame, **options)
    if ms.kind in ("qwen", "qwen3"):
        return _local_qwen(ms, frame, **options)
    if ms.kind == "sim":
        from realm.sim import make_simulated_grounder

        if ground_truth is not None:
            options = {
                "instances": ground_truth.instances,
                "prompts": ground_truth.prompts,
                "set_queries": ground_truth.set_queries,
                **options,
            }
        if "instances" not in options or "prompts" not in options:
            raise ConfigError(
                f"grounder spec {ms.text!r}: a simulated grounder needs a synthetic scene's ground truth "
                "(ground_truth=, or instances= and prompts=)"
            )
        return make_simulated_grounder(ms.text, **options)
    raise ConfigError(
        f"unknown grounder spec {ms.text!r}: expected http(s)://HOST[:PORT][/PATH][#MODEL], qwen:DIR, qwen3:DIR or sim[:KEY=VALUE,...]"
    )


def _local_qwen(ms: ModelSpec, frame: BoxFrame | str | None, **options: Any) -> Grounder:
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
    if frame is not None and parse_frame(frame) is not own:
        name = example.rsplit("-", 1)[0]
        raise ConfigError(
            f"grounder spec {ms.text!r}: a local {name} answers in the {own} frame, not {frame!r}"
        )
    return cls(ms.target, **options)


def build_segmenter(
    spec: str | ModelSpec,
    *,
    device: str = "cpu",
    ground_truth: GroundTruth | None = None,
    **options: Any,
) -> BoxSegmenter:
    """The box segmenter ``spec`` names: ``sam:DIR`` or a SAM / SAM 2 folder, ``sam3:DIR`` (SAM 3: its
    tracker for boxes, its detector for concept prompts), ``sim[:KEY=VALUE,...]``, or
    ``sim-concept[:KEY=VALUE,...]`` (SIMULATED, concept prompts too; bound to ``ground_truth``, the
    synthetic scene's prompt tables)."""
    ms = parse_spec(spec)
    if ms.kind == "sim":
        from realm.sim import make_simulated_segmenter

        return make_simulated_segmenter(ms.text, **options)
    if ms.kind == "sim-concept":
        from realm.sim import make_simulated_concept_segmenter

        if ground_truth is None:
            raise ConfigError(
                f"segmenter spec {ms.text!r}: a simulated concept segmenter needs a synthetic scene's ground truth"
            )
        return make_simulated_concept_segmenter(
            ms.text,
            instances=ground_truth.instances,
            prompts=ground_truth.prompts,
            set_queries=ground_truth.set_queries,
            **options,
        )
    if ms.kind == "sam3" and ms.target:
        from realm.models._sam3 import Sam3Segmenter

        return Sam3Segmenter(ms.target, device=device, **options)
    if ms.kind in ("sam", "path") and ms.target:
        from realm.models._sam import SamBoxSegmenter

        return SamBoxSegmenter(ms.target, device=device, **options)
    raise ConfigError(
        f"unknown segmenter spec {ms.text!r}: expected sim[:KEY=VALUE,...], sim-concept[:KEY=VALUE,...], "
        "sam:DIR, sam3:DIR or a SAM folder"
    )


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
