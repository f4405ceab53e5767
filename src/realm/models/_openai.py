"""Grounder over an OpenAI-compatible chat-completions HTTP API (vLLM, SGLang, Ollama, LM Studio,
OpenAI, Gemini's OpenAI endpoint, ...).

One request per view: the view is resized for the model's :class:`BoxFrame` (``smart_resize`` for
Qwen2.5-VL, so its absolute-pixel answers are in a known frame), sent as a base64 data URL after the
grounding system prompt, optionally with a strict ``response_format`` JSON schema, and the reply is
read by :func:`realm.models._parse.parse_grounding`.

Failure policy:

- Configuration problems raise :class:`ModelError` (one line) from :meth:`OpenAIGrounder.check` or the
  call that meets them: the server is unreachable on first contact (connection refused, DNS), the
  model is unknown (404, or an error naming the model), or authentication fails (401/403).
- Transient problems (429, 5xx, timeouts, dropped connections, refused connections after the server
  was reached once) are retried at most ``max_retries`` times with exponential backoff plus seeded
  jitter, honouring ``Retry-After``, within ``total_timeout_s`` per view; when they persist the view's
  answer is ``Grounding(found=False, error=...)`` so an agent loop carries on.
- A 400 that rejects ``response_format`` (servers without structured outputs) is retried once without
  it, and the grounder remembers not to send it again.

The API key is read from the environment variable ``api_key_env`` (only when set: local servers need
none) and sent as a Bearer header. It is never logged, printed, put in errors, reprs or
``Grounding.extra``, and any echo of it in server text is replaced by ``***``.
"""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import dataclasses
import io
import json
import logging
import os
import re
import ssl
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Literal

import httpx
import numpy as np

from realm._util import rng
from realm.errors import ConfigError, ModelError
from realm.models._frames import (
    QWEN_MAX_PIXELS,
    QWEN_MIN_PIXELS,
    WH,
    BoxFrame,
    frame_for_model,
    model_input_size,
)
from realm.models._parse import parse_grounding
from realm.models._prompt import grounding_response_format, grounding_system_prompt, grounding_user_prompt
from realm.models._types import Grounding, ViewContext

log = logging.getLogger("realm.models.openai")

MAX_RESPONSE_BYTES = 8 << 20
"""Bodies larger than this are not read (no grounding reply is that long)."""
MAX_ERROR_CHARS = 200
"""Server error messages are cut to this many characters in errors."""
_SCHEMA_WORDS = re.compile(r"response_format|json_schema|json schema|structured output|guided|grammar", re.I)
_MODEL_WORDS = re.compile(
    r"model\b.{0,80}(not (?:found|exist|available|supported|served)|does not exist|unknown|invalid)"
    r"|(?:unknown|invalid|no such) model",
    re.I | re.S,
)


@dataclass(frozen=True)
class OpenAIGrounderConfig:
    """Options of :class:`OpenAIGrounder` (everything but the server URL and the model name)."""

    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key; sent as a Bearer token only when set."""
    frame: str | None = None
    """Box frame (qwen2.5, norm1000, gemini, pixels, norm1); None picks it from the model name."""
    request_timeout_s: float = 30.0
    """Limit of one HTTP request, from sending to the last byte of the answer (seconds)."""
    max_retries: int = 2
    """Retries after a transient failure (429, 5xx, timeout, dropped connection); 0 = one attempt."""
    total_timeout_s: float = 90.0
    """Limit of one view's whole answer, retries and waits included (seconds)."""
    min_pixels: int = QWEN_MIN_PIXELS
    """Lower pixel budget of a sent view (qwen2.5 frame: smart_resize's min_pixels)."""
    max_pixels: int = QWEN_MAX_PIXELS
    """Upper pixel budget of a sent view; larger views are downscaled (smart_resize for qwen2.5)."""
    temperature: float = 0.0
    """Sampling temperature (0 = greedy, reproducible)."""
    max_tokens: int = 512
    """Upper bound on the reply's length in tokens."""
    use_json_schema: Literal["auto", "on", "off"] = "auto"
    """Send a strict JSON-schema ``response_format``: auto = unless the server rejects it, on, off."""
    concurrency: int = 8
    """Requests this grounder keeps in flight at most (per event loop, and across threads for ``ground``)."""
    backoff_base_s: float = 0.5
    """Wait before the first retry; doubled for each further retry (seconds)."""
    backoff_max_s: float = 8.0
    """Cap of the exponential wait before jitter (seconds)."""
    jitter: float = 0.25
    """Each wait is multiplied by 1 + jitter * u, u uniform in [0, 1) from a seeded generator."""
    seed: int = 0
    """Seed of the jitter generator."""
    connect_timeout_s: float = 5.0
    """Limit of opening the TCP/TLS connection (seconds; capped by request_timeout_s)."""
    image_format: Literal["png", "jpeg"] = "png"
    """Encoding of the sent view (PNG is lossless; JPEG is smaller)."""
    jpeg_quality: int = 90
    """JPEG quality when image_format is jpeg."""
    image_detail: Literal["high", "low", "auto", "none"] = "high"
    """OpenAI ``image_url.detail`` hint; "none" leaves the field out."""
    min_side_px: float = 1.0
    """Boxes with a side shorter than this after clipping (original pixels) are rejected."""


def chat_completions_url(base_url: str) -> httpx.URL:
    """The chat-completions endpoint of ``base_url``.

    ``http://h:8000`` -> ``http://h:8000/v1/chat/completions``; ``.../v1`` (or any other path, as the
    OpenAI SDK's ``base_url``) -> ``.../v1/chat/completions``; a URL already ending in
    ``/chat/completions`` is kept.
    """
    try:
        url = httpx.URL(base_url.strip())
    except Exception as e:
        raise ConfigError(
            f"model server URL {safe_url(base_url)!r} is not a URL ({type(e).__name__})"
        ) from None
    if url.scheme not in ("http", "https") or not url.host:
        raise ConfigError(f"model server URL {safe_url(base_url)!r} must be http(s)://host[:port][/path]")
    path = url.path.rstrip("/")
    if not path.endswith("/chat/completions"):
        path = (path or "/v1") + "/chat/completions"
    return url.copy_with(path=path, fragment=None)


def models_url(base_url: str) -> httpx.URL:
    """The ``GET /models`` endpoint beside :func:`chat_completions_url`."""
    url = chat_completions_url(base_url)
    return url.copy_with(path=url.path[: -len("/chat/completions")] + "/models")


def encode_image_data_url(
    image: np.ndarray, size_wh: WH, *, image_format: str = "png", jpeg_quality: int = 90
) -> str:
    """(H, W, 3) uint8 RGB -> ``data:image/...;base64,...`` of the image resized (bicubic) to ``size_wh``."""
    from PIL import Image

    pil = Image.fromarray(np.ascontiguousarray(image), mode="RGB")
    if pil.size != tuple(size_wh):
        pil = pil.resize((int(size_wh[0]), int(size_wh[1])), Image.Resampling.BICUBIC)
    buf = io.BytesIO()
    if image_format == "jpeg":
        pil.save(buf, format="JPEG", quality=int(jpeg_quality))
        mime = "image/jpeg"
    else:
        pil.save(buf, format="PNG", compress_level=1)
        mime = "image/png"
    return f"data:{mime};base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


class _Secret:
    """Holds the API key; prints as ``***`` everywhere."""

    __slots__ = ("_value",)

    def __init__(self, value: str):
        self._value = value

    def reveal(self) -> str:
        return self._value

    def __repr__(self) -> str:
        return "'***'"

    __str__ = __repr__


@dataclass
class _Request:
    """One view prepared for sending."""

    messages: list[dict[str, Any]]
    orig_wh: WH
    input_wh: WH


@dataclass
class _Outcome:
    """What one HTTP attempt came to."""

    kind: Literal["ok", "retry", "schema", "fatal", "fail"]
    message: str = ""
    text: str = ""
    retry_after: float | None = None
    finish_reason: str | None = None


@dataclass
class _ViewState:
    """Bookkeeping of one view's attempts."""

    start: float
    deadline: float
    attempts: int = 0
    retries: int = 0
    schema_dropped: bool = False
    waited_s: float = 0.0


class OpenAIGrounder:
    """Grounder over an OpenAI-compatible ``/chat/completions`` endpoint.

    ``base_url``: server URL (see :func:`chat_completions_url`); ``model``: the served model name, which
    also picks the box frame (:func:`frame_for_model`) unless ``frame=`` is given; ``options``: fields
    of :class:`OpenAIGrounderConfig` (``request_timeout_s``, ``max_retries``, ``total_timeout_s``,
    ``max_pixels``, ``temperature``, ``use_json_schema``, ``concurrency``, ...).
    """

    def __init__(self, base_url: str, model: str, **options: Any):
        if "use_json_schema" in options and isinstance(options["use_json_schema"], bool):
            options["use_json_schema"] = "on" if options["use_json_schema"] else "off"
        try:
            cfg = OpenAIGrounderConfig(**options)
        except TypeError as e:
            raise ConfigError(f"OpenAIGrounder: {e}") from None
        _check_config(cfg)
        if not str(model).strip():
            raise ConfigError(f"OpenAIGrounder for {safe_url(base_url)}: model name is empty")
        self.config = cfg
        self.model = str(model).strip()
        self.url = chat_completions_url(base_url)
        self.models_url = models_url(base_url)
        self.frame: BoxFrame = frame_for_model(self.model, cfg.frame)
        self.name = f"openai:{self.model}"
        key = os.environ.get(cfg.api_key_env, "") if cfg.api_key_env else ""
        self._api_key = _Secret(key) if key.strip() else None
        self._use_schema = cfg.use_json_schema != "off"
        self._contacted = False
        self._rng = rng(cfg.seed)
        self._lock = threading.Lock()
        self._thread_sem = threading.BoundedSemaphore(cfg.concurrency)
        self._loop_sems: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, asyncio.Semaphore] = (
            weakref.WeakKeyDictionary()
        )
        self._ssl: ssl.SSLContext | None = None

    def __repr__(self) -> str:
        return f"OpenAIGrounder(url={safe_url(str(self.url))!r}, model={self.model!r}, frame={self.frame.value!r})"

    # ------------------------------------------------------------------------------------------ public

    @property
    def display_url(self) -> str:
        """The endpoint URL without credentials or query (safe to print)."""
        return safe_url(str(self.url))

    def check(self) -> None:
        """Raise :class:`ModelError` (one line) unless the server answers and serves ``model``.

        Uses ``GET /models``; servers without it pass when they answer at all.
        """
        cfg = self.config
        where = self.display_url
        try:
            with httpx.Client(timeout=self._timeout(cfg.request_timeout_s), verify=self._verify()) as client:
                resp = client.get(self.models_url, headers=self._headers())
        except httpx.ConnectError as e:
            raise ModelError(f"cannot reach model server at {where}: {_conn_reason(e)}") from None
        except httpx.TimeoutException:
            raise ModelError(
                f"model server at {where} did not answer within {cfg.request_timeout_s:g} s"
            ) from None
        except httpx.HTTPError as e:
            raise ModelError(f"model server at {where} failed: {type(e).__name__}") from None
        self._contacted = True
        if resp.status_code in (401, 403):
            raise ModelError(self._auth_message(resp.status_code))
        if resp.status_code != 200:
            return  # no /models endpoint: nothing more to check here
        try:
            ids = [str(m.get("id", "")) for m in resp.json().get("data", []) if isinstance(m, dict)]
        except (ValueError, AttributeError):
            return
        served = {i for i in ids if i} | {i.removeprefix("models/") for i in ids if i}
        if served and self.model not in served and self.model.removeprefix("models/") not in served:
            shown = ", ".join(sorted(ids)[:8]) + (", ..." if len(ids) > 8 else "")
            raise ModelError(
                f"model {self.model!r} is not served at {where} (it serves: {self._redact(shown)})"
            )

    def ground(self, image: np.ndarray, query: str, *, context: ViewContext | None = None) -> Grounding:
        """Box the object ``query`` means in ``image`` ((H, W, 3) uint8 RGB); see the module docstring.
        ``context`` (ground truth, for simulated models) is ignored."""
        with self._thread_sem:
            try:
                asyncio.get_running_loop()
            except RuntimeError:
                return asyncio.run(self._aground_unlimited(image, query))
            with concurrent.futures.ThreadPoolExecutor(1) as pool:  # called from async code: own thread
                return pool.submit(asyncio.run, self._aground_unlimited(image, query)).result()

    async def aground(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> Grounding:
        """Async :meth:`ground` (at most ``concurrency`` in flight per event loop)."""
        loop = asyncio.get_running_loop()
        with self._lock:
            sem = self._loop_sems.get(loop)
            if sem is None:
                sem = self._loop_sems[loop] = asyncio.Semaphore(self.config.concurrency)
        async with sem:
            return await self._aground_unlimited(image, query)

    def backoff_delay(self, retry_index: int, retry_after: float | None = None) -> float:
        """Seconds to wait before retry ``retry_index`` (0-based): capped exponential times seeded jitter,
        and at least ``retry_after`` when the server asked for it."""
        cfg = self.config
        with self._lock:
            u = float(self._rng.random())
        delay = min(cfg.backoff_max_s, cfg.backoff_base_s * 2.0**retry_index) * (1.0 + cfg.jitter * u)
        return max(delay, retry_after) if retry_after is not None else delay

    # -------------------------------------------------------------------------------------------- core

    async def _aground_unlimited(self, image: np.ndarray, query: str) -> Grounding:
        t0 = time.monotonic()
        st = _ViewState(start=t0, deadline=t0 + self.config.total_timeout_s)
        req = await asyncio.to_thread(self._prepare, image, query)
        outcome, with_schema = await self._exchange(req.messages, st, schema=True)
        if outcome.kind == "ok":
            return self._answer(req, st, outcome, with_schema)
        return self._failure(req, st, outcome.message)

    def complete(self, prompt: str, *, max_tokens: int | None = None) -> str:
        """The reply text to a text-only ``prompt`` (for the edit commands' instruction parsing), with
        the same timeouts, retries, ``Retry-After`` handling and secret redaction as grounding;
        :class:`ModelError` (one line) when no usable reply came."""
        messages = [{"role": "user", "content": prompt}]

        async def run() -> str:
            t0 = time.monotonic()
            st = _ViewState(start=t0, deadline=t0 + self.config.total_timeout_s)
            outcome, _ = await self._exchange(messages, st, schema=False, max_tokens=max_tokens)
            if outcome.kind != "ok":
                attempts = f"after {st.attempts} attempt{'s' if st.attempts != 1 else ''}"
                raise ModelError(f"{self.name} at {self.display_url}: {outcome.message} ({attempts})")
            return outcome.text

        with self._thread_sem:
            try:
                asyncio.get_running_loop()
            except RuntimeError:
                return asyncio.run(run())
            with concurrent.futures.ThreadPoolExecutor(1) as pool:  # called from async code: own thread
                return pool.submit(asyncio.run, run()).result()

    async def _exchange(
        self,
        messages: list[dict[str, Any]],
        st: _ViewState,
        *,
        schema: bool,
        max_tokens: int | None = None,
    ) -> tuple[_Outcome, bool]:
        """The request loop of one answer: attempts, retries with backoff within ``st.deadline``, and
        (with ``schema``) the JSON-schema fallback. Returns the 'ok' outcome or the last failing one,
        and whether the schema was sent; raises :class:`ModelError` on a fatal answer."""
        cfg = self.config
        async with httpx.AsyncClient(
            timeout=self._timeout(cfg.request_timeout_s), verify=self._verify(), trust_env=True
        ) as client:
            while True:
                with_schema = schema and self._use_schema
                payload = self._payload(messages, with_schema, max_tokens=max_tokens)
                outcome = await self._attempt(client, payload, st)
                st.attempts += 1
                if outcome.kind == "ok":
                    return outcome, with_schema
                if outcome.kind == "fatal":
                    raise ModelError(outcome.message)
                if outcome.kind == "schema" and cfg.use_json_schema == "auto" and not st.schema_dropped:
                    log.info("%s rejects response_format; retrying without it (remembered)", self.display_url)
                    st.schema_dropped = True
                    with self._lock:
                        self._use_schema = False
                    continue
                if outcome.kind != "retry" or st.retries >= cfg.max_retries:
                    return outcome, with_schema
                delay = self.backoff_delay(st.retries, outcome.retry_after)
                left = st.deadline - time.monotonic()
                if delay >= left:
                    why = (
                        "Retry-After"
                        if outcome.retry_after is not None and outcome.retry_after >= left
                        else "backoff"
                    )
                    msg = f"{outcome.message}; {why} wait {delay:.2f} s exceeds the time left ({max(left, 0):.2f} s)"
                    return _Outcome("fail", msg), with_schema
                st.retries += 1
                log.debug(
                    "retry %d/%d in %.2f s after: %s", st.retries, cfg.max_retries, delay, outcome.message
                )
                await asyncio.sleep(delay)
                st.waited_s += delay

    async def _attempt(self, client: httpx.AsyncClient, payload: dict[str, Any], st: _ViewState) -> _Outcome:
        cfg = self.config
        limit = min(cfg.request_timeout_s, st.deadline - time.monotonic())
        if limit <= 0:
            return _Outcome("fail", f"total time budget of {cfg.total_timeout_s:g} s spent")
        with_schema = "response_format" in payload
        try:
            async with asyncio.timeout(limit):
                async with client.stream(
                    "POST", self.url, json=payload, headers=self._headers(), timeout=self._timeout(limit)
                ) as resp:
                    self._contacted = True
                    body = bytearray()
                    async for chunk in resp.aiter_bytes():
                        body += chunk
                        if len(body) > MAX_RESPONSE_BYTES:
                            return _Outcome("fail", f"server answer exceeds {MAX_RESPONSE_BYTES} bytes")
                    return self._classify(resp.status_code, resp.headers, bytes(body), with_schema)
        except TimeoutError:
            return _Outcome("retry", f"timeout: no complete answer within {limit:.2f} s")
        except httpx.ConnectError as e:
            if not self._contacted:
                return _Outcome(
                    "fatal", f"cannot reach model server at {self.display_url}: {_conn_reason(e)}"
                )
            return _Outcome("retry", f"connection failed: {_conn_reason(e)}")
        except httpx.TimeoutException as e:
            return _Outcome("retry", f"timeout ({type(e).__name__}) after {limit:.2f} s")
        except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError, httpx.NetworkError) as e:
            return _Outcome("retry", f"connection dropped ({type(e).__name__})")
        except httpx.HTTPError as e:
            return _Outcome("fail", f"HTTP failure ({type(e).__name__})")

    def _classify(self, status: int, headers: httpx.Headers, body: bytes, with_schema: bool) -> _Outcome:
        """Decide what an HTTP answer means (pure apart from redaction)."""
        text = self._redact(body.decode("utf-8", errors="replace"))
        try:
            data = json.loads(text) if text.strip() else None
        except ValueError:
            data = None
        message = _error_message(data, text)
        where = self.display_url
        if (
            status == 200
            and isinstance(data, dict)
            and isinstance(data.get("choices"), list)
            and data["choices"]
        ):
            choice: dict[str, Any] = data["choices"][0] if isinstance(data["choices"][0], dict) else {}
            msg: dict[str, Any] = choice["message"] if isinstance(choice.get("message"), dict) else {}
            content = _content_text(msg.get("content"))
            if not content.strip() and isinstance(msg.get("refusal"), str):
                content = msg["refusal"]
            return _Outcome(
                "ok", text=self._redact(content), finish_reason=_str_or_none(choice.get("finish_reason"))
            )
        if status == 200:
            if isinstance(data, dict) and "error" in data and _MODEL_WORDS.search(message):
                return _Outcome(
                    "fatal", f"model server at {where} does not know model {self.model!r}: {message}"
                )
            return _Outcome("fail", f"malformed server answer (HTTP 200 without choices): {message}")
        if status == 429 or status == 408 or 500 <= status <= 599:
            return _Outcome("retry", f"HTTP {status}: {message}", retry_after=_retry_after(headers))
        if status == 404:
            return _Outcome(
                "fatal", f"model server at {where} answered 404 for model {self.model!r}: {message}"
            )
        if status in (401, 403):
            return _Outcome("fatal", self._auth_message(status))
        if status in (400, 422) and with_schema and _SCHEMA_WORDS.search(message):
            return _Outcome("schema", f"HTTP {status}: {message}")
        if status in (400, 422) and _MODEL_WORDS.search(message):
            return _Outcome("fatal", f"model server at {where} rejects model {self.model!r}: {message}")
        return _Outcome("fail", f"HTTP {status}: {message}")

    # ------------------------------------------------------------------------------------------ pieces

    def _prepare(self, image: np.ndarray, query: str) -> _Request:
        if not (
            isinstance(image, np.ndarray)
            and image.ndim == 3
            and image.shape[2] == 3
            and image.dtype == np.uint8
        ):
            got = f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', type(image).__name__)}"
            raise ConfigError(f"{self.name}: image must be (H, W, 3) uint8 RGB, got {got}")
        h, w = image.shape[:2]
        orig_wh = (int(w), int(h))
        cfg = self.config
        input_wh = model_input_size(orig_wh, self.frame, min_pixels=cfg.min_pixels, max_pixels=cfg.max_pixels)
        url = encode_image_data_url(
            image, input_wh, image_format=cfg.image_format, jpeg_quality=cfg.jpeg_quality
        )
        image_part: dict[str, Any] = {"type": "image_url", "image_url": {"url": url}}
        if cfg.image_detail != "none":
            image_part["image_url"]["detail"] = cfg.image_detail
        messages: list[dict[str, Any]] = [
            {"role": "system", "content": grounding_system_prompt(self.frame, input_wh)},
            {"role": "user", "content": [image_part, {"type": "text", "text": grounding_user_prompt(query)}]},
        ]
        return _Request(messages, orig_wh, input_wh)

    def _payload(
        self, messages: list[dict[str, Any]], with_schema: bool, *, max_tokens: int | None = None
    ) -> dict[str, Any]:
        cfg = self.config
        payload: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            "temperature": cfg.temperature,
            "max_tokens": cfg.max_tokens if max_tokens is None else max_tokens,
            "stream": False,
        }
        if with_schema:
            payload["response_format"] = grounding_response_format(self.frame)
        return payload

    def _answer(self, req: _Request, st: _ViewState, outcome: _Outcome, with_schema: bool) -> Grounding:
        g = parse_grounding(
            outcome.text,
            frame=self.frame,
            orig_wh=req.orig_wh,
            input_wh=req.input_wh,
            min_side_px=self.config.min_side_px,
        )
        extra = {**g.extra, **self._extra(req, st), "json_schema": with_schema}
        if outcome.finish_reason is not None:
            extra["finish_reason"] = outcome.finish_reason
        return dataclasses.replace(g, latency_s=time.monotonic() - st.start, extra=extra)

    def _failure(self, req: _Request, st: _ViewState, message: str) -> Grounding:
        msg = self._redact(f"{message} (after {st.attempts} attempt{'s' if st.attempts != 1 else ''})")
        log.warning("%s: %s", self.name, msg)
        return Grounding(
            found=False,
            box_xyxy=None,
            error=msg,
            latency_s=time.monotonic() - st.start,
            extra={"frame": self.frame.value, **self._extra(req, st)},
        )

    def _extra(self, req: _Request, st: _ViewState) -> dict[str, Any]:
        return {
            "model": self.model,
            "attempts": st.attempts,
            "retries": st.retries,
            "waited_s": round(st.waited_s, 4),
            "orig_wh": list(req.orig_wh),
            "input_wh": list(req.input_wh),
        }

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key is not None:
            headers["Authorization"] = f"Bearer {self._api_key.reveal()}"
        return headers

    def _timeout(self, limit: float) -> httpx.Timeout:
        return httpx.Timeout(limit, connect=min(self.config.connect_timeout_s, limit))

    def _verify(self) -> ssl.SSLContext:
        """One TLS context per grounder (building one per request costs ~50 ms)."""
        with self._lock:
            if self._ssl is None:
                self._ssl = _default_ssl_context()
            return self._ssl

    def _redact(self, text: str) -> str:
        if self._api_key is not None and len(self._api_key.reveal()) >= 4:
            text = text.replace(self._api_key.reveal(), "***")
        return text

    def _auth_message(self, status: int) -> str:
        env = self.config.api_key_env
        state = "is set" if self._api_key is not None else "is not set"
        return f"model server at {self.display_url} refused authentication (HTTP {status}); ${env} {state}"


# ------------------------------------------------------------------------------------------ helpers


def _check_config(cfg: OpenAIGrounderConfig) -> None:
    positive = ("request_timeout_s", "total_timeout_s", "connect_timeout_s")
    for name in positive:
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"OpenAIGrounder: {name}={getattr(cfg, name)!r} must be > 0")
    for name in ("max_retries", "backoff_base_s", "backoff_max_s", "jitter"):
        if not getattr(cfg, name) >= 0:
            raise ConfigError(f"OpenAIGrounder: {name}={getattr(cfg, name)!r} must be >= 0")
    if cfg.concurrency < 1 or cfg.max_tokens < 1:
        raise ConfigError(
            f"OpenAIGrounder: concurrency={cfg.concurrency} and max_tokens={cfg.max_tokens} must be >= 1"
        )
    if cfg.use_json_schema not in ("auto", "on", "off"):
        raise ConfigError(f"OpenAIGrounder: use_json_schema={cfg.use_json_schema!r} must be auto, on or off")
    if cfg.image_format not in ("png", "jpeg"):
        raise ConfigError(f"OpenAIGrounder: image_format={cfg.image_format!r} must be png or jpeg")
    if not 0 < cfg.min_pixels <= cfg.max_pixels:
        raise ConfigError(
            f"OpenAIGrounder: min_pixels={cfg.min_pixels} max_pixels={cfg.max_pixels} need 0 < min <= max"
        )


def _default_ssl_context() -> ssl.SSLContext:
    """The TLS context httpx would build by default (certifi's CA bundle when available)."""
    try:
        import certifi

        return ssl.create_default_context(cafile=certifi.where())
    except ImportError:  # pragma: no cover - certifi ships with httpx
        return ssl.create_default_context()


def safe_url(url: str) -> str:
    """``url`` without user info, query or fragment (safe to print)."""
    return re.sub(r"^([a-zA-Z][\w+.-]*://)[^/@]*@", r"\1", url.strip()).split("?", 1)[0].split("#", 1)[0]


def _conn_reason(exc: Exception) -> str:
    text = str(exc).lower()
    if "refused" in text:
        return "connection refused"
    if "name or service" in text or "nodename" in text or "getaddrinfo" in text or "resolve" in text:
        return "host name not found"
    return f"connection failed ({type(exc).__name__})"


def _content_text(content: Any) -> str:
    """``message.content`` as text: a string, or the text parts of a list of content parts."""
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        parts = [p.get("text", "") for p in content if isinstance(p, dict) and isinstance(p.get("text"), str)]
        return "".join(parts)
    return ""


def _error_message(data: Any, text: str) -> str:
    """One line from an error body: ``error.message`` / ``message`` / ``detail`` or the raw text."""
    msg: Any = None
    if isinstance(data, dict):
        err = data.get("error")
        msg = err.get("message") if isinstance(err, dict) else err
        msg = msg or data.get("message") or data.get("detail")
    msg = msg if isinstance(msg, str) and msg.strip() else (text or "(empty body)")
    return " ".join(str(msg).split())[:MAX_ERROR_CHARS]


def _retry_after(headers: httpx.Headers) -> float | None:
    """Seconds from a ``Retry-After`` header (delta seconds or an HTTP date); None when absent or bad."""
    value = headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        from email.utils import parsedate_to_datetime

        return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError, IndexError, OverflowError):
        return None


def _str_or_none(v: Any) -> str | None:
    return v if isinstance(v, str) else None
