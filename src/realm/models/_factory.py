"""``build_grounder(spec)``: one string picks the grounding backend.

Spec grammar::

    http(s)://HOST[:PORT][/PATH][#MODEL]   OpenAI-compatible chat-completions server (OpenAIGrounder).
                                           The model is MODEL after '#', else ``model=``, else the one
                                           model the server lists at GET /models.
    qwen:DIR                               Local Qwen2.5-VL transformers checkpoint directory
                                           (realm.models._qwen_local.QwenVLGrounder).
    sim | sim:KEY=VALUE[,KEY=VALUE...]     Simulated grounder reading synthetic ground truth
                                           (realm.sim.make_simulated_grounder), e.g. "sim:p=0.3,seed=1";
                                           needs ``instances=`` and ``prompts=``.

Extra keyword options go to the backend (OpenAIGrounder options, QwenVLGrounder keywords, or
make_simulated_grounder keywords). Anything else is a :class:`ConfigError` naming the spec.
"""

from __future__ import annotations

import json
from typing import Any

from realm.errors import ConfigError, ModelError
from realm.models import _http
from realm.models._frames import BoxFrame, parse_frame
from realm.models._types import Grounder

DISCOVER_TIMEOUT_S = 10.0
"""Limit of the whole GET /models call that finds the served model when none is named (seconds; the
body is capped at realm.models._http.MAX_BODY_BYTES)."""


def build_grounder(
    spec: str,
    *,
    model: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    frame: BoxFrame | str | None = None,
    **options: Any,
) -> Grounder:
    """The grounder ``spec`` names (see the module docstring for the grammar)."""
    text = str(spec).strip()
    low = text.lower()
    if low.startswith(("http://", "https://")):
        from realm.models._openai import OpenAIGrounder

        url, _, fragment = text.partition("#")
        name = (
            fragment.strip()
            or (model.strip() if model else "")
            or discover_model(url, api_key_env=api_key_env)
        )
        return OpenAIGrounder(url, name, api_key_env=api_key_env, frame=frame, **options)
    if low.startswith("qwen:"):
        path = text[len("qwen:") :].strip()
        if not path:
            raise ConfigError(
                f"grounder spec {spec!r}: 'qwen:' needs a model directory, e.g. qwen:/models/Qwen2.5-VL-7B"
            )
        if frame is not None and parse_frame(frame) is not BoxFrame.QWEN25:
            raise ConfigError(
                f"grounder spec {spec!r}: a local Qwen2.5-VL answers in the qwen2.5 frame, not {frame!r}"
            )
        from realm.models._qwen_local import QwenVLGrounder

        return QwenVLGrounder(path, **options)
    if low == "sim" or low.startswith("sim:"):
        from realm.sim import make_simulated_grounder

        try:
            return make_simulated_grounder(text, **options)
        except TypeError as e:
            raise ConfigError(
                f"grounder spec {spec!r}: {e} (a simulated grounder needs instances= and prompts=)"
            ) from None
    raise ConfigError(
        f"unknown grounder spec {spec!r}: expected http(s)://HOST[:PORT][/PATH][#MODEL], qwen:DIR or sim[:KEY=VALUE,...]"
    )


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
