"""Grounder over an OpenAI-compatible chat-completions HTTP API (vLLM, SGLang, Ollama, LM Studio,
OpenAI, Gemini's OpenAI endpoint, ...).

One request per view: the view is resized for the model's :class:`BoxFrame` (``smart_resize`` for
Qwen2.5-VL, so its absolute-pixel answers are in a known frame), sent as a base64 data URL after the
grounding system prompt, optionally with a strict ``response_format`` JSON schema, and the reply is
read by :func:`realm.models._parse.parse_grounding`. The user turn puts the query's text BEFORE the image,
so servers with prefix caching (vLLM's ``--enable-prefix-caching``) reuse the system prompt and the
query across the views of one query; views go as JPEG (``jpeg_quality`` 90) by default, at the pixel
budget of :mod:`realm.models._frames`. Each view's call is recorded into the active
:class:`~realm.models._accounting.QueryAccounting` (image size and bytes as sent, attempts, and the
``usage`` tokens when the server reports them; also in ``Grounding.extra["usage"]``).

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
import contextvars
import dataclasses
import io
import json
import logging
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
from realm.models import _http
from realm.models._accounting import record_call
from realm.models._frames import (
    QWEN_MAX_PIXELS,
    QWEN_MIN_PIXELS,
    WH,
    BoxFrame,
    frame_for_model,
    model_input_size,
)
from realm.models._parse import parse_grounding, parse_multi_grounding
from realm.models._prompt import (
    grounding_response_format,
    grounding_system_prompt,
    grounding_user_prompt,
    multi_grounding_response_format,
    multi_grounding_system_prompt,
    multi_grounding_user_prompt,
)
from realm.models._types import Grounding, MultiGrounding, ViewContext

log = logging.getLogger("realm.models.openai")

MAX_RESPONSE_BYTES = _http.MAX_BODY_BYTES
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
    image_format: Literal["png", "jpeg"] = "jpeg"
    """Encoding of the sent view (JPEG: a few times smaller than PNG, so faster to send and decode; PNG is
    lossless)."""
    jpeg_quality: int = 90
    """JPEG quality (1-95) when image_format is jpeg."""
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
    multi: bool = False
    """Asked with the multi-target prompt (answered as a :class:`MultiGrounding`)."""
    image_bytes: int = 0
    """Encoded size of the sent image."""
    schema: bool = True
    """Send the answer's JSON schema as ``response_format`` (when the server takes it)."""
    max_tokens: int | None = None
    """Reply token limit; None: ``OpenAIGrounderConfig.max_tokens``."""


@dataclass
class _Outcome:
    """What one HTTP attempt came to."""

    kind: Literal["ok", "retry", "schema", "fatal", "fail"]
    message: str = ""
    text: str = ""
    retry_after: float | None = None
    finish_reason: str | None = None
    usage: dict[str, int] | None = None
    """``usage`` of a 200 answer (prompt/completion tokens), when the server reports it."""


@dataclass
class _ViewState:
    """Bookkeeping of one view's attempts."""

    start: float
    deadline: float
    attempts: int = 0
    retries: int = 0
    schema_dropped: bool = False
    waited_s: float = 0.0
    issued: float = 0.0
    """``time.perf_counter()`` when the caller asked (before waiting for a concurrency slot)."""


class OpenAIGrounder:
    """Grounder over an OpenAI-compatible ``/chat/completions`` endpoint.

    ``base_url``: server URL (see :func:`chat_completions_url`); ``model``: the served model name, which
    also picks the box frame (:func:`frame_for_model`) unless ``frame=`` is given; ``options``: fields
    of :class:`OpenAIGrounderConfig` (``request_timeout_s``, ``max_retries``, ``total_timeout_s``,
    ``max_pixels``, ``temperature``, ``use_json_schema``, ``concurrency``, ...).
    """

    simulated = False
    """A real model (it never reads ground truth)."""
    records_calls = True
    """Each answered view is recorded into the active QueryAccounting (see realm.models._accounting)."""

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
        key = _http.api_key_from_env(cfg.api_key_env)
        self._api_key = _Secret(key) if key else None
        self._use_schema = cfg.use_json_schema != "off"
        self._contacted = False
        self._rng = rng(cfg.seed)
        self._lock = threading.Lock()
        self._thread_sem = threading.BoundedSemaphore(cfg.concurrency)
        self._loop_sems: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, asyncio.Semaphore] = (
            weakref.WeakKeyDictionary()
        )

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
            resp = _http.fetch(
                "GET",
                self.models_url,
                deadline_s=cfg.request_timeout_s,
                connect_s=cfg.connect_timeout_s,
                headers=self._headers(),
            )
        except _http.HttpFailure as e:
            if e.kind == "connect":
                raise ModelError(f"cannot reach model server at {where}: {e}") from None
            if e.kind == "timeout":
                raise ModelError(
                    f"model server at {where} did not answer within {cfg.request_timeout_s:g} s"
                ) from None
            raise ModelError(f"model server at {where} failed: {e}") from None
        self._contacted = True
        if resp.status in (401, 403):
            raise ModelError(self._auth_message(resp.status))
        if resp.status != 200:
            return  # no /models endpoint: nothing more to check here
        try:
            ids = [str(m.get("id", "")) for m in json.loads(resp.body).get("data", []) if isinstance(m, dict)]
        except (ValueError, AttributeError):
            return
        served = {i for i in ids if i} | {i.removeprefix("models/") for i in ids if i}
        if served and self.model not in served and self.model.removeprefix("models/") not in served:
            shown = ", ".join(sorted(ids)[:8]) + (", ..." if len(ids) > 8 else "")
            raise ModelError(
                f"model {self.model!r} is not served at {where} (it serves: {self._clean(shown)})"
            )

    def ground(self, image: np.ndarray, query: str, *, context: ViewContext | None = None) -> Grounding:
        """Box the object ``query`` means in ``image`` ((H, W, 3) uint8 RGB); see the module docstring.
        ``context`` (ground truth, for simulated models) is ignored."""
        issued = time.perf_counter()
        with self._thread_sem:
            return _run_coroutine(self._aground_unlimited(image, query, issued=issued))

    async def aground(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> Grounding:
        """Async :meth:`ground` (at most ``concurrency`` in flight per event loop)."""
        return await self._aground_limited(image, query, multi=False)

    def ground_multi(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Box EVERY object ``query`` means (zero, one or several) with the multi-target prompt
        (:func:`~realm.models._prompt.multi_grounding_system_prompt`); failures as for :meth:`ground`."""
        issued = time.perf_counter()
        with self._thread_sem:
            return _run_coroutine(self._aground_unlimited(image, query, multi=True, issued=issued))

    async def aground_multi(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Async :meth:`ground_multi` (shares the ``concurrency`` limit with :meth:`aground`)."""
        return await self._aground_limited(image, query, multi=True)

    async def _aground_limited(self, image: np.ndarray, query: str, *, multi: bool) -> Any:
        """One view under this event loop's ``concurrency`` semaphore; a call the caller cancels (a
        round deadline) is still recorded as a call made."""
        issued = time.perf_counter()
        loop = asyncio.get_running_loop()
        with self._lock:
            sem = self._loop_sems.get(loop)
            if sem is None:
                sem = self._loop_sems[loop] = asyncio.Semaphore(self.config.concurrency)
        try:
            async with sem:
                return await self._aground_unlimited(image, query, multi=multi, issued=issued)
        except asyncio.CancelledError:
            record_call("mllm", issued=issued, ok=False, cancelled=True)
            raise

    def backoff_delay(self, retry_index: int, retry_after: float | None = None) -> float:
        """Seconds to wait before retry ``retry_index`` (0-based): capped exponential times seeded jitter,
        and at least ``retry_after`` when the server asked for it."""
        cfg = self.config
        with self._lock:
            u = float(self._rng.random())
        delay = min(cfg.backoff_max_s, cfg.backoff_base_s * 2.0**retry_index) * (1.0 + cfg.jitter * u)
        return max(delay, retry_after) if retry_after is not None else delay

    # -------------------------------------------------------------------------------------------- core

    async def _aground_unlimited(
        self, image: np.ndarray, query: str, multi: bool = False, issued: float | None = None
    ) -> Any:
        t0 = time.monotonic()
        st = _ViewState(
            start=t0, deadline=t0 + self.config.total_timeout_s, issued=issued or time.perf_counter()
        )
        req = await asyncio.to_thread(self._prepare, image, query, multi)
        outcome, with_schema = await self._exchange(req, st)
        if outcome.kind == "ok":
            return self._answer(req, st, outcome, with_schema)
        return self._failure(req, st, outcome.message)

    def complete(self, prompt: str, *, max_tokens: int | None = None) -> str:
        """The reply text to a text-only ``prompt`` (for the edit commands' instruction parsing), with
        the same transport, timeouts, retries, ``Retry-After`` handling and secret redaction as
        grounding; :class:`ModelError` (one line) when no usable reply came."""
        req = _Request(
            [{"role": "user", "content": prompt}], (0, 0), (0, 0), schema=False, max_tokens=max_tokens
        )

        async def run() -> str:
            t0 = time.monotonic()
            st = _ViewState(start=t0, deadline=t0 + self.config.total_timeout_s, issued=time.perf_counter())
            outcome, _ = await self._exchange(req, st)
            if outcome.kind != "ok":
                attempts = f"after {st.attempts} attempt{'s' if st.attempts != 1 else ''}"
                raise ModelError(
                    f"{self.name} at {self.display_url}: {self._clean(outcome.message)} ({attempts})"
                )
            return outcome.text

        with self._thread_sem:
            return _run_coroutine(run())

    async def _exchange(self, req: _Request, st: _ViewState) -> tuple[_Outcome, bool]:
        """The request loop of one answer: attempts, retries with backoff within ``st.deadline``, and
        (with ``req.schema``) the JSON-schema fallback. Returns the 'ok' outcome or the last failing
        one, and whether the schema was sent; raises :class:`ModelError` on a fatal answer."""
        cfg = self.config
        async with _http.async_client(
            deadline_s=cfg.request_timeout_s, connect_s=cfg.connect_timeout_s
        ) as client:
            while True:
                with_schema = req.schema and self._use_schema
                outcome = await self._attempt(client, req, st, with_schema)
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

    async def _attempt(
        self, client: httpx.AsyncClient, req: _Request, st: _ViewState, with_schema: bool
    ) -> _Outcome:
        cfg = self.config
        limit = min(cfg.request_timeout_s, st.deadline - time.monotonic())
        if limit <= 0:
            return _Outcome("fail", f"total time budget of {cfg.total_timeout_s:g} s spent")
        payload = self._payload(req, with_schema)
        try:
            resp = await _http.afetch(
                client,
                "POST",
                self.url,
                deadline_s=limit,
                connect_s=cfg.connect_timeout_s,
                max_bytes=MAX_RESPONSE_BYTES,
                headers=self._headers(),
                json=payload,
            )
        except _http.HttpFailure as e:
            if e.kind == "connect" and not self._contacted:
                return _Outcome("fatal", f"cannot reach model server at {self.display_url}: {e}")
            if e.kind == "connect":
                return _Outcome("retry", f"connection failed: {e}")
            return _Outcome("retry" if e.kind in ("timeout", "dropped") else "fail", str(e))
        self._contacted = True
        return self._classify(resp.status, resp.headers, resp.body, with_schema)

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
                "ok",
                text=self._redact(content),
                finish_reason=_str_or_none(choice.get("finish_reason")),
                usage=_usage(data.get("usage")),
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

    def _prepare(self, image: np.ndarray, query: str, multi: bool = False) -> _Request:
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
        system = (multi_grounding_system_prompt if multi else grounding_system_prompt)(self.frame, input_wh)
        user = (multi_grounding_user_prompt if multi else grounding_user_prompt)(query)
        # the text precedes the image: servers with prefix caching (vLLM) reuse the system prompt and the
        # query's tokens across every view of the same size and query
        messages: list[dict[str, Any]] = [
            {"role": "system", "content": system},
            {"role": "user", "content": [{"type": "text", "text": user}, image_part]},
        ]
        return _Request(messages, orig_wh, input_wh, multi, image_bytes=_data_url_bytes(url))

    def _payload(self, req: _Request, with_schema: bool) -> dict[str, Any]:
        cfg = self.config
        payload: dict[str, Any] = {
            "model": self.model,
            "messages": req.messages,
            "temperature": cfg.temperature,
            "max_tokens": cfg.max_tokens if req.max_tokens is None else req.max_tokens,
            "stream": False,
        }
        if with_schema:
            fmt = multi_grounding_response_format if req.multi else grounding_response_format
            payload["response_format"] = fmt(self.frame)
        return payload

    def _answer(self, req: _Request, st: _ViewState, outcome: _Outcome, with_schema: bool) -> Any:
        g = (parse_multi_grounding if req.multi else parse_grounding)(
            outcome.text,
            frame=self.frame,
            orig_wh=req.orig_wh,
            input_wh=req.input_wh,
            min_side_px=self.config.min_side_px,
        )
        extra = {**g.extra, **self._extra(req, st), "json_schema": with_schema}
        if outcome.finish_reason is not None:
            extra["finish_reason"] = outcome.finish_reason
        if outcome.usage is not None:
            extra["usage"] = dict(outcome.usage)
        self._account(req, st, ok=True, usage=outcome.usage)
        return dataclasses.replace(g, latency_s=time.monotonic() - st.start, extra=extra)

    def _failure(self, req: _Request, st: _ViewState, message: str) -> Any:
        msg = self._clean(f"{message} (after {st.attempts} attempt{'s' if st.attempts != 1 else ''})")
        log.warning("%s: %s", self.name, msg)
        self._account(req, st, ok=False, usage=None)
        if req.multi:
            extra = {"frame": self.frame.value, **self._extra(req, st)}
            return MultiGrounding((), error=msg, latency_s=time.monotonic() - st.start, extra=extra)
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

    def _account(self, req: _Request, st: _ViewState, *, ok: bool, usage: dict[str, int] | None) -> None:
        """Record this view's call into the active :class:`~realm.models._accounting.QueryAccounting`."""
        usage = usage or {}
        record_call(
            "mllm",
            issued=st.issued,
            ok=ok,
            image_wh=tuple(req.input_wh),
            orig_wh=tuple(req.orig_wh),
            image_bytes=req.image_bytes,
            prompt_tokens=usage.get("prompt_tokens"),
            completion_tokens=usage.get("completion_tokens"),
            attempts=st.attempts,
        )

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key is not None:
            headers["Authorization"] = f"Bearer {self._api_key.reveal()}"
        return headers

    def _verify(self) -> ssl.SSLContext:
        """The transport's TLS context (cached; honours SSL_CERT_FILE / SSL_CERT_DIR)."""
        return _http.ssl_context()

    def _clean(self, text: str) -> str:
        """Server-derived text safe to print: key redacted, control characters escaped."""
        return _http.clean(text, [self._api_key.reveal() if self._api_key else None], limit=1000)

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
    if not 1 <= cfg.jpeg_quality <= 95:
        raise ConfigError(f"OpenAIGrounder: jpeg_quality={cfg.jpeg_quality!r} must be in 1..95")
    if not 0 < cfg.min_pixels <= cfg.max_pixels:
        raise ConfigError(
            f"OpenAIGrounder: min_pixels={cfg.min_pixels} max_pixels={cfg.max_pixels} need 0 < min <= max"
        )


def _run_coroutine(coro: Any) -> Any:
    """Run ``coro`` to completion from synchronous code (in its own thread when a loop is running here,
    with this context's variables, so the active accounting sees its calls)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(contextvars.copy_context().run, asyncio.run, coro).result()


def _default_ssl_context() -> ssl.SSLContext:
    """The transport's TLS context (see :func:`realm.models._http.ssl_context`)."""
    return _http.ssl_context()


def safe_url(url: str) -> str:
    """``url`` without user info, query or fragment (safe to print)."""
    return re.sub(r"^([a-zA-Z][\w+.-]*://)[^/@]*@", r"\1", url.strip()).split("?", 1)[0].split("#", 1)[0]


_conn_reason = _http.connect_reason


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
    return _http.clean(str(msg), limit=MAX_ERROR_CHARS)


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


def _usage(v: Any) -> dict[str, int] | None:
    """``prompt_tokens`` / ``completion_tokens`` of an OpenAI ``usage`` object (None when absent or bad)."""
    if not isinstance(v, dict):
        return None
    out = {k: int(v[k]) for k in ("prompt_tokens", "completion_tokens") if isinstance(v.get(k), int)}
    return out or None


def _data_url_bytes(url: str) -> int:
    """Decoded size of a base64 ``data:`` URL's payload."""
    b64 = url.partition(",")[2]
    return len(b64) * 3 // 4 - b64[-2:].count("=")


def _str_or_none(v: Any) -> str | None:
    return v if isinstance(v, str) else None
