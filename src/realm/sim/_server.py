"""A latency-faithful OpenAI-compatible test server answering from ground truth (an EVALUATION TOOL).

:class:`LatencyServer` speaks the subset of vLLM's OpenAI API that realm uses (``POST
/v1/chat/completions``, ``GET /v1/models``, ``GET /health``), bound to 127.0.0.1, and behaves like a
batch-limited vLLM serving a vision-language model, as far as a client can tell:

* **latency**: a request holds one of ``concurrency`` batch slots (vLLM's ``--max-num-seqs``) for its
  service time (the reply's own computation inside it) ``latency_s * (1 + jitter * u)``, ``u`` uniform in [-1, 1], times ``tail_factor`` for a
  share ``tail_rate`` of the replies (the slow tail); requests beyond ``concurrency`` wait in FIFO order.
  Every draw is seeded by ``(seed, the request's image and text, how often that exact request came)``,
  so the latencies do not depend on arrival order or threads;
* **usage**: ``prompt_tokens`` = the text's UTF-8 bytes / ``chars_per_token`` (rounded up; there is no
  tokenizer) + per image Qwen2.5-VL's count: one token per 28x28 patch of the image as the server's
  processor resizes it (``smart_resize`` within ``min_pixels``/``max_pixels``, like
  ``--mm-processor-kwargs``) + 2 (vision start/end); ``completion_tokens`` the same estimate of the reply;
* **limits**: more images than ``limit_images`` (``--limit-mm-per-prompt``), or prompt + ``max_tokens``
  beyond ``max_model_len`` (``--max-model-len``), answer HTTP 400 as vLLM does; an unknown model 404.

**What it answers.** An *answerer* turns (the decoded image exactly as sent, the request's text) into
the reply text. The default, :class:`GroundTruthAnswerer`, is realm.sim's
:class:`~realm.sim.SimulatedGrounder` (same seeded error model, same answers for the same view key and
query) answering for THE view it received, in the box frame of the served model's name
(:func:`realm.models.frame_for_model`: absolute pixels of the image as sent for Qwen2.5-VL):

* the **view** is identified by nearest match in a :class:`ViewRegistry` of the views the evaluation
  client rendered, each registered with its key, ground-truth id map and a 24x24 thumbnail of its RGB
  (``POST /sim/views``, or :meth:`ViewRegistry.add` in-process; :class:`ServedSimGrounder` registers
  each view just before asking the real :class:`~realm.models.OpenAIGrounder` about it). The received
  image's thumbnail is compared with every registered one by mean absolute difference (0-255); the
  nearest wins when within ``match_tolerance``, and among views within ``tie_margin`` of it (the same
  camera rendered at two resolutions) the one whose pixel count is closest to the received image's.
  Resizing to the model's budget and JPEG at quality 90 move a thumbnail by about one grey level, two
  different views by tens, so the match is exact in practice and costs one 24x24 resize per request;
  an image matching no registered view is answered HTTP 422;
* the **query** is the longest text of the prompt table contained in the request's text (whatever the
  prompt's wording around it);
* the box, in pixels of the registered view, is converted to the model's frame of the received image
  (:func:`realm.models.to_model_frame`) and written as the grounding prompt asks; malformed replies of
  the error model are sent as they are.

A failing request never stops the server (it answers 500 with a one-line message).
"""

from __future__ import annotations

import base64
import binascii
import collections
import hashlib
import io
import json
import logging
import math
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np

from realm._util import bounded, check_bounds
from realm.errors import ConfigError, ModelError
from realm.models import (
    QWEN_MAX_PIXELS,
    QWEN_MIN_PIXELS,
    BoxFrame,
    frame_for_model,
    qwen_image_tokens,
    smart_resize,
    to_model_frame,
)
from realm.sim._masks import seeded_rng
from realm.sim._models import SimGrounderConfig, SimulatedGrounder, SimView, normalize_query

log = logging.getLogger("realm.sim.server")

THUMB_SIDE = 24
"""Side of the square RGB thumbnails views are matched by."""
MAX_BODY_BYTES = 64 << 20
"""Request bodies larger than this are refused (HTTP 413)."""
VISION_WRAP_TOKENS = 2
"""Tokens around each image besides its patches (Qwen2.5-VL's vision start and end)."""

Answerer = Callable[[np.ndarray, str], str]
"""(image as sent (H, W, 3) uint8, the request's text) -> the reply text."""


@dataclass(frozen=True)
class LatencyConfig:
    """How long the simulated server takes (see the module docstring)."""

    latency_s: float = bounded(1.5, ge=0.0)
    """Service time of one request once it holds a batch slot (seconds)."""
    jitter: float = bounded(0.1, ge=0.0, le=1.0)
    """Each service time is multiplied by 1 + jitter * u, u uniform in [-1, 1]."""
    tail_rate: float = bounded(0.1, ge=0.0, le=1.0)
    """Share of the replies that are slow."""
    tail_factor: float = bounded(3.0, ge=1.0)
    """A slow reply's service time is this multiple of the normal one."""
    concurrency: int = bounded(16, ge=1)
    """Requests served at once (a batch-limited server, vLLM's --max-num-seqs); the rest queue (FIFO)."""
    seed: int = 0
    """Seed of the latency draws."""

    def __post_init__(self) -> None:
        check_bounds(self)

    def service_time(self, *parts: str) -> float:
        """Seconds one request holds its slot, drawn from ``(seed, *parts)``."""
        u_jitter, u_tail = seeded_rng(self.seed, "latency", *parts).random(2)
        t = self.latency_s * (1.0 + self.jitter * (2.0 * u_jitter - 1.0))
        return t * (self.tail_factor if u_tail < self.tail_rate else 1.0)


@dataclass(frozen=True)
class ServerConfig:
    """Options of :class:`LatencyServer`."""

    model: str = "Qwen/Qwen2.5-VL-7B-Instruct"
    """The served model name (``GET /v1/models``); it also picks the box frame of the replies."""
    host: str = "127.0.0.1"
    """Address to bind."""
    port: int = 0
    """Port to bind (0: any free port)."""
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    """Service time, jitter, slow tail, batch slots."""
    min_pixels: int = QWEN_MIN_PIXELS
    """Lower pixel budget of the server's image processor (for the image token count)."""
    max_pixels: int = QWEN_MAX_PIXELS
    """Upper pixel budget of the server's image processor (vLLM: --mm-processor-kwargs max_pixels)."""
    limit_images: int = bounded(1, ge=1)
    """Images allowed in one request (vLLM: --limit-mm-per-prompt); more answer HTTP 400."""
    max_model_len: int = bounded(32768, ge=1)
    """Prompt plus max_tokens allowed (vLLM: --max-model-len); more answer HTTP 400."""
    chars_per_token: float = bounded(4.0, gt=0.0)
    """Text tokens are estimated as ceil(UTF-8 bytes / this)."""
    match_tolerance: float = 12.0
    """Largest mean absolute thumbnail difference (0-255) at which a received image is a registered view."""
    tie_margin: float = 2.0
    """Registered views within this of the nearest one are told apart by pixel count."""
    registry_size: int = 512
    """Registered views kept (the oldest are forgotten first)."""

    def __post_init__(self) -> None:
        check_bounds(self)


class HTTPFailure(Exception):
    """An HTTP error answer: status and one-line message."""

    def __init__(self, status: int, message: str, kind: str = "BadRequestError"):
        super().__init__(message)
        self.status, self.message, self.kind = status, message, kind


# ------------------------------------------------------------------------------------------ views


def thumbnail(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (THUMB_SIDE, THUMB_SIDE, 3) float32 box-filtered thumbnail."""
    from PIL import Image

    pil = Image.fromarray(np.ascontiguousarray(image), mode="RGB")
    return np.asarray(pil.resize((THUMB_SIDE, THUMB_SIDE), Image.Resampling.BOX), dtype=np.float32)


@dataclass(frozen=True)
class RegisteredView:
    """A view the evaluation client rendered: its key, ground truth and thumbnail."""

    key: str
    gt_ids: np.ndarray
    """(H, W) ground-truth instance ids at the rendered size."""
    thumb: np.ndarray
    """(THUMB_SIDE, THUMB_SIDE, 3) float32."""

    @property
    def wh(self) -> tuple[int, int]:
        return int(self.gt_ids.shape[1]), int(self.gt_ids.shape[0])


class ViewRegistry:
    """Thread-safe store of registered views, matched by thumbnail (see the module docstring)."""

    def __init__(self, *, tolerance: float = 12.0, tie_margin: float = 2.0, size: int = 512):
        self.tolerance, self.tie_margin, self.size = float(tolerance), float(tie_margin), int(size)
        self._views: collections.OrderedDict[str, RegisteredView] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._views)

    def add(self, key: str, image_or_thumb: np.ndarray, gt_ids: np.ndarray) -> None:
        """Register view ``key``: its render (H, W, 3) uint8 or thumbnail, and its (H, W) ground truth.
        A key registered again replaces the earlier view."""
        gt = np.asarray(gt_ids)
        if gt.ndim != 2 or not np.issubdtype(gt.dtype, np.integer):
            raise ConfigError(f"view {key!r}: ground truth must be an integer (H, W) array, got {gt.shape}")
        img = np.asarray(image_or_thumb)
        if img.shape == (THUMB_SIDE, THUMB_SIDE, 3) and img.dtype != np.uint8:
            thumb = img.astype(np.float32)
        else:
            if img.shape[:2] != gt.shape or img.ndim != 3 or img.dtype != np.uint8:
                raise ConfigError(
                    f"view {key!r}: image {img.shape} {img.dtype} must be (H, W, 3) uint8 like its ground "
                    f"truth {gt.shape}"
                )
            thumb = thumbnail(img)
        if gt.size and gt.min() >= 0:  # ids in the smallest type (a 640x480 room view: 300 KB, not 1.2 MB)
            gt = gt.astype(np.min_scalar_type(int(gt.max())), copy=False)
        view = RegisteredView(str(key), gt, thumb)
        with self._lock:
            self._views.pop(view.key, None)
            self._views[view.key] = view
            while len(self._views) > self.size:
                self._views.popitem(last=False)

    def identify(self, image: np.ndarray) -> RegisteredView:
        """The registered view ``image`` (as received) shows; :class:`HTTPFailure` 422 when none does."""
        with self._lock:
            views = list(self._views.values())
        if not views:
            raise HTTPFailure(422, "no view is registered with this simulated server (POST /sim/views)")
        t = thumbnail(image)
        dist = np.array([float(np.abs(v.thumb - t).mean()) for v in views])
        best = float(dist.min())
        if best > self.tolerance:
            raise HTTPFailure(
                422,
                f"the image matches no registered view (nearest differs by {best:.1f} grey levels, "
                f"tolerance {self.tolerance:g})",
            )
        area = float(image.shape[0] * image.shape[1])
        near = [i for i in np.flatnonzero(dist <= best + self.tie_margin).tolist()]
        pick = min(near, key=lambda i: (abs(math.log(views[i].wh[0] * views[i].wh[1] / area)), dist[i]))
        return views[pick]


def encode_view(key: str, image: np.ndarray, gt_ids: np.ndarray) -> dict[str, Any]:
    """The JSON body of ``POST /sim/views`` for one rendered view (thumbnail + zlib'd ids, in the smallest
    of uint8 / uint16 / int32 that holds them)."""
    gt = np.asarray(gt_ids)
    lo, hi = (int(gt.min()), int(gt.max())) if gt.size else (0, 0)
    dtype = "u1" if 0 <= lo and hi < 256 else ("<u2" if 0 <= lo and hi < 65536 else "<i4")
    gt = np.ascontiguousarray(gt.astype(dtype))
    thumb = np.clip(np.round(thumbnail(image)), 0, 255).astype(np.uint8)
    return {
        "key": str(key),
        "width": int(gt.shape[1]),
        "height": int(gt.shape[0]),
        "thumbnail": base64.b64encode(thumb.tobytes()).decode("ascii"),
        "gt_ids": base64.b64encode(zlib.compress(gt.tobytes(), 1)).decode("ascii"),
        "dtype": dtype,
    }


def _decode_view(body: Mapping[str, Any]) -> tuple[str, np.ndarray, np.ndarray]:
    try:
        key, w, h = str(body["key"]), int(body["width"]), int(body["height"])
        thumb = np.frombuffer(base64.b64decode(body["thumbnail"]), np.uint8)
        dtype = str(body.get("dtype", "<i4"))
        if dtype not in ("u1", "<u2", "<i4"):
            raise ValueError(f"dtype {dtype!r} is not u1, <u2 or <i4")
        gt = np.frombuffer(zlib.decompress(base64.b64decode(body["gt_ids"])), dtype)
        return key, thumb.reshape(THUMB_SIDE, THUMB_SIDE, 3).astype(np.float32), gt.reshape(h, w).copy()
    except (KeyError, TypeError, ValueError, binascii.Error, zlib.error) as e:
        raise HTTPFailure(400, f"bad view registration ({type(e).__name__}: {e})") from None


# ------------------------------------------------------------------------------------------ answers


def format_answer(
    frame: BoxFrame, values: Sequence[float] | None, label: str, category: str, why: str
) -> str:
    """The one JSON object the grounding prompt asks for, with the box already in ``frame``'s values."""
    from realm.models import box_key

    if values is not None:
        box: list[float] | None = (
            [round(float(v), 3) for v in values] if frame is BoxFrame.NORM1 else [round(v) for v in values]
        )
    else:
        box = None
    return json.dumps(
        {
            "found": box is not None,
            box_key(frame): box,
            "label": label if box is not None else "",
            "category": category if box is not None else "",
            "explanation": why,
        }
    )


class GroundTruthAnswerer:
    """Answers like :class:`~realm.sim.SimulatedGrounder` for the registered view an image shows
    (an EVALUATION TOOL reading ground truth; see the module docstring)."""

    def __init__(self, grounder: SimulatedGrounder, prompts: Mapping[str, Any], registry: ViewRegistry):
        self.grounder = grounder
        self.registry = registry
        self.frame = BoxFrame.PIXELS
        texts = set()
        for name, groups in prompts.items():
            texts.add(normalize_query(name))
            for g in groups.values():
                texts.update(normalize_query(t) for t in ([g] if isinstance(g, str) else g))
        self._texts = sorted((t for t in texts if t), key=len, reverse=True)

    def query_of(self, text: str) -> str | None:
        """The longest prompt-table text contained in ``text`` (None when none is)."""
        norm = normalize_query(text)
        return next((t for t in self._texts if t in norm), None)

    def __call__(self, image: np.ndarray, text: str) -> str:
        view = self.registry.identify(image)
        query = self.query_of(text)
        if query is None:
            return format_answer(self.frame, None, "", "", "The query names nothing in this scene.")
        g = self.grounder.ground(None, query, context=SimView(view.key, view.gt_ids))
        if g.found and g.box_xyxy is not None:
            sent_wh = (int(image.shape[1]), int(image.shape[0]))
            values = to_model_frame(g.box_xyxy, self.frame, view.wh, sent_wh)
            return format_answer(self.frame, values, g.label, g.category, g.explanation)
        if g.extra.get("sim_malformed"):
            return g.raw_text
        return format_answer(self.frame, None, "", "", g.explanation or "Nothing fits the query.")


# ------------------------------------------------------------------------------------------ server


@dataclass
class ServerStats:
    """Counters of a :class:`LatencyServer` (read with :meth:`LatencyServer.stats`)."""

    requests: int = 0
    """Chat-completion requests answered 200."""
    errors: int = 0
    """Requests answered with an HTTP error."""
    in_service: int = 0
    """Requests holding a batch slot now."""
    max_in_service: int = 0
    """Most requests that held a slot at once."""
    max_waiting: int = 0
    """Most requests that waited for a slot at once."""
    waiting: int = 0
    service_s: list[float] = field(default_factory=list)
    """Drawn service time of every answered request."""
    prompt_tokens: int = 0
    completion_tokens: int = 0


class LatencyServer:
    """The OpenAI-compatible test server (see the module docstring). Use as a context manager, or
    :meth:`start` / :meth:`stop`; :attr:`base_url` is ``http://127.0.0.1:PORT/v1``."""

    def __init__(
        self, answerer: Answerer, cfg: ServerConfig = ServerConfig(), *, registry: ViewRegistry | None = None
    ):
        if cfg.host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("latency server binds %s, not the loopback address", cfg.host)
        self.cfg = cfg
        self.answerer = answerer
        self.registry = registry
        self.frame = frame_for_model(cfg.model)
        if isinstance(answerer, GroundTruthAnswerer):
            answerer.frame = self.frame
        self._slots = threading.BoundedSemaphore(cfg.latency.concurrency)
        self._lock = threading.Lock()
        self._seen: collections.Counter[str] = collections.Counter()
        self._stats = ServerStats()
        self._httpd = _HTTPServer((cfg.host, cfg.port), _Handler)
        self._httpd.app = self
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def base_url(self) -> str:
        return f"http://{self.cfg.host}:{self.port}/v1"

    def start(self) -> LatencyServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="latency-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted."""
        self._httpd.serve_forever()

    def stop(self) -> None:
        """Stop a server started with :meth:`start` and close its socket."""
        self._httpd.shutdown()
        self.close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def close(self) -> None:
        """Close the listening socket (after :meth:`serve_forever` returned)."""
        self._httpd.server_close()

    def __enter__(self) -> LatencyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def stats(self) -> ServerStats:
        """A copy of the counters."""
        with self._lock:
            s = self._stats
            return ServerStats(**{**s.__dict__, "service_s": list(s.service_s)})

    # -------------------------------------------------------------------- requests
    def models_body(self) -> dict[str, Any]:
        return {
            "object": "list",
            "data": [
                {
                    "id": self.cfg.model,
                    "object": "model",
                    "owned_by": "realm-sim",
                    "max_model_len": self.cfg.max_model_len,
                }
            ],
        }

    def register(self, body: Any) -> dict[str, Any]:
        if self.registry is None:
            raise HTTPFailure(404, "this server has no view registry")
        items = body if isinstance(body, list) else [body]
        for item in items:
            key, thumb, gt = _decode_view(item if isinstance(item, Mapping) else {})
            self.registry.add(key, thumb, gt)
        return {"registered": len(items)}

    def image_tokens(self, wh: tuple[int, int]) -> int:
        """Qwen2.5-VL's token count of an image of ``wh`` as its processor resizes it."""
        h, w = smart_resize(wh[1], wh[0], min_pixels=self.cfg.min_pixels, max_pixels=self.cfg.max_pixels)
        return qwen_image_tokens((w, h)) + VISION_WRAP_TOKENS

    def text_tokens(self, text: str) -> int:
        return math.ceil(len(text.encode("utf-8")) / self.cfg.chars_per_token)

    def chat(self, body: Any) -> dict[str, Any]:
        """Answer one chat-completions body (blocks for the queue wait and the service time)."""
        cfg = self.cfg
        if not isinstance(body, dict) or not isinstance(body.get("messages"), list):
            raise HTTPFailure(400, "body must be a JSON object with a 'messages' list")
        if body.get("model") != cfg.model:
            raise HTTPFailure(404, f"The model `{body.get('model')}` does not exist.", "NotFoundError")
        texts, urls = _split_messages(body["messages"])
        if len(urls) > cfg.limit_images:
            raise HTTPFailure(400, f"At most {cfg.limit_images} image(s) may be provided in one request.")
        images = [_decode_image(u) for u in urls]
        text = "\n".join(texts)
        prompt_tokens = self.text_tokens(text) + sum(
            self.image_tokens((i.shape[1], i.shape[0])) for i in images
        )
        max_tokens = body.get("max_tokens") or body.get("max_completion_tokens") or 16
        if not isinstance(max_tokens, int) or max_tokens < 1:
            raise HTTPFailure(400, f"max_tokens={max_tokens!r} must be a positive integer")
        if prompt_tokens + max_tokens > cfg.max_model_len:
            raise HTTPFailure(
                400,
                f"This model's maximum context length is {cfg.max_model_len} tokens. However, you requested "
                f"{prompt_tokens + max_tokens} tokens ({prompt_tokens} in the messages, {max_tokens} in the "
                f"completion).",
            )
        if not images:
            raise HTTPFailure(400, "a grounding request needs an image")
        digest = hashlib.blake2b(("\x1f".join(texts + urls)).encode(), digest_size=16).hexdigest()
        with self._lock:
            self._seen[digest] += 1
            nth = self._seen[digest]
        service = cfg.latency.service_time(digest, str(nth))
        reply = self._serve(service, lambda: self.answerer(images[0], text))
        completion_tokens = min(self.text_tokens(reply), max_tokens)
        with self._lock:
            self._stats.requests += 1
            self._stats.service_s.append(service)
            self._stats.prompt_tokens += prompt_tokens
            self._stats.completion_tokens += completion_tokens
        return {
            "id": f"chatcmpl-{digest[:24]}-{nth}",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": cfg.model,
            "choices": [
                {"index": 0, "message": {"role": "assistant", "content": reply}, "finish_reason": "stop"}
            ],
            "usage": {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            },
        }

    def _serve(self, seconds: float, answer: Callable[[], str]) -> str:
        """Wait for a batch slot (FIFO), compute the reply in it and hold it until ``seconds`` have passed
        since the slot was taken: the answer's own computation (ground-truth lookup, an evaluation
        artifact) is part of the service time, not added to it."""
        with self._lock:
            self._stats.waiting += 1
            self._stats.max_waiting = max(self._stats.max_waiting, self._stats.waiting)
        self._slots.acquire()
        try:
            with self._lock:
                s = self._stats
                s.waiting -= 1
                s.in_service += 1
                s.max_in_service = max(s.max_in_service, s.in_service)
            t0 = time.perf_counter()
            reply = answer()
            time.sleep(max(0.0, seconds - (time.perf_counter() - t0)))
            return reply
        finally:
            with self._lock:
                self._stats.in_service -= 1
            self._slots.release()

    def count_error(self) -> None:
        with self._lock:
            self._stats.errors += 1


def _split_messages(messages: list[Any]) -> tuple[list[str], list[str]]:
    """(text parts, image URLs) of OpenAI chat messages, in order."""
    texts: list[str] = []
    urls: list[str] = []
    for m in messages:
        content = m.get("content") if isinstance(m, dict) else None
        if isinstance(content, str):
            texts.append(content)
            continue
        if not isinstance(content, list):
            raise HTTPFailure(400, "each message needs a 'content' string or list of parts")
        for part in content:
            if not isinstance(part, dict):
                raise HTTPFailure(400, "content parts must be objects")
            if part.get("type") == "text" and isinstance(part.get("text"), str):
                texts.append(part["text"])
            elif part.get("type") == "image_url":
                url = part.get("image_url", {})
                url = url.get("url") if isinstance(url, dict) else url
                if not isinstance(url, str):
                    raise HTTPFailure(400, "image_url needs a 'url'")
                urls.append(url)
            else:
                raise HTTPFailure(400, f"unsupported content part type {part.get('type')!r}")
    return texts, urls


def _decode_image(url: str) -> np.ndarray:
    """A ``data:image/...;base64,...`` URL -> (H, W, 3) uint8 RGB."""
    from PIL import Image, UnidentifiedImageError

    head, sep, data = url.partition(",")
    if not (sep and head.startswith("data:image/") and head.endswith(";base64")):
        raise HTTPFailure(400, "only base64 data:image/... URLs are supported by this test server")
    try:
        with Image.open(io.BytesIO(base64.b64decode(data, validate=True))) as im:
            return np.asarray(im.convert("RGB"))
    except (binascii.Error, ValueError, UnidentifiedImageError, OSError) as e:
        raise HTTPFailure(400, f"cannot decode the image ({type(e).__name__})") from None


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    app: LatencyServer


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: _HTTPServer

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        log.debug("%s " + format, self.address_string(), *args)

    def _send(self, status: int, obj: Any) -> None:
        data = json.dumps(obj).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _fail(self, e: HTTPFailure) -> None:
        self.server.app.count_error()
        self._send(e.status, {"error": {"message": e.message, "type": e.kind, "code": e.status}})

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        app = self.server.app
        path = self.path.split("?", 1)[0].rstrip("/")
        if path in ("/v1/models", "/models"):
            self._send(200, app.models_body())
        elif path == "/health":
            self._send(200, {})
        elif path == "/sim/stats":
            s = app.stats()
            self._send(200, {k: v for k, v in s.__dict__.items() if k != "service_s"})
        else:
            self._fail(HTTPFailure(404, f"no route {path!r}", "NotFoundError"))

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        app = self.server.app
        path = self.path.split("?", 1)[0].rstrip("/")
        try:
            n = int(self.headers.get("Content-Length") or 0)
            if n > MAX_BODY_BYTES:
                self.close_connection = True
                raise HTTPFailure(413, f"request body of {n} bytes exceeds {MAX_BODY_BYTES}")
            raw = self.rfile.read(n) if n > 0 else b""
            try:
                body = json.loads(raw) if raw else None
            except ValueError:
                raise HTTPFailure(400, "body is not JSON") from None
            if path in ("/v1/chat/completions", "/chat/completions"):
                self._send(200, app.chat(body))
            elif path == "/sim/views":
                self._send(200, app.register(body))
            else:
                raise HTTPFailure(404, f"no route {path!r}", "NotFoundError")
        except HTTPFailure as e:
            self._fail(e)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except Exception as e:  # a failing request never stops the server
            log.exception("request failed")
            self._fail(HTTPFailure(500, f"{type(e).__name__}: {e}"[:200], "InternalServerError"))


# ------------------------------------------------------------------------------------------ builders


def ground_truth_server(
    instances: Sequence[Mapping[str, Any] | Any],
    prompts: Mapping[str, Mapping[str, Sequence[str]]],
    cfg: ServerConfig = ServerConfig(),
    *,
    p: float = 0.3,
    seed: int = 0,
    grounder_cfg: SimGrounderConfig | None = None,
) -> LatencyServer:
    """A :class:`LatencyServer` answering with realm.sim's simulated grounder (``p``, ``seed``,
    ``grounder_cfg``) for the views registered with it (not started)."""
    registry = ViewRegistry(tolerance=cfg.match_tolerance, tie_margin=cfg.tie_margin, size=cfg.registry_size)
    grounder = SimulatedGrounder(instances, prompts, p=p, seed=seed, cfg=grounder_cfg or SimGrounderConfig())
    return LatencyServer(GroundTruthAnswerer(grounder, prompts, registry), cfg, registry=registry)


class ServedSimGrounder:
    """The simulated grounder as served by a :class:`LatencyServer`, asked through a real
    :class:`~realm.models.OpenAIGrounder` (an EVALUATION TOOL).

    The agent hands every grounder each view's ground truth as ``context=`` when it has any (real models
    ignore it); this one registers the view with the server (``POST /sim/views``: key, thumbnail, ground truth) and then asks
    ``inner`` about the image, over HTTP like any real model. Registration costs a few milliseconds per
    view and is inside the call's time.
    """

    records_calls = True
    """``inner`` (an OpenAIGrounder) records each call into the active QueryAccounting."""
    simulated = True
    """The answers come from the simulated grounder (an evaluation tool), whatever the transport."""

    def __init__(self, inner: Any, server_url: str):
        import httpx

        self.inner = inner
        self.name = f"simulated-served({inner.name})"
        url = httpx.URL(server_url.rstrip("/"))
        self._views_url = url.copy_with(path="/sim/views")
        self._ssl: Any = None
        """One TLS context for every registration (building one per client costs ~50 ms)."""

    async def aground(self, image: np.ndarray, query: str, *, context: SimView | None = None) -> Any:
        import httpx

        view = context
        if view is not None:
            if self._ssl is None:
                import ssl

                self._ssl = ssl.create_default_context()
            try:
                async with httpx.AsyncClient(timeout=30.0, trust_env=False, verify=self._ssl) as client:
                    resp = await client.post(self._views_url, json=encode_view(view.key, image, view.gt_ids))
            except httpx.HTTPError as e:
                raise ModelError(
                    f"{self.name}: cannot register view {view.key!r} ({type(e).__name__})"
                ) from None
            if resp.status_code != 200:
                raise ModelError(
                    f"{self.name}: registering view {view.key!r} answered HTTP {resp.status_code}"
                )
        return await self.inner.aground(image, query)

    def ground(self, image: np.ndarray, query: str, *, context: SimView | None = None) -> Any:
        import asyncio

        return asyncio.run(self.aground(image, query, context=context))
