"""OpenAIGrounder against a local OpenAI-compatible chat-completions server (127.0.0.1, free port)."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from PIL import Image

from realm.errors import ConfigError, ModelError
from realm.models._frames import smart_resize
from realm.models._openai import OpenAIGrounder, chat_completions_url
from realm.models._types import ground_many

SECRET = "sk-test-5ecret-value-42"
FAST = dict(backoff_base_s=0.01, backoff_max_s=0.05, request_timeout_s=2.0, total_timeout_s=5.0)
"""Small waits so the suite stays fast."""


# ------------------------------------------------------------------------------------------ the server


def completion(content, *, finish_reason="stop", model="m"):
    return {
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": 0,
        "model": model,
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": finish_reason}
        ],
        "usage": {"prompt_tokens": 10, "completion_tokens": 10, "total_tokens": 20},
    }


def echo_values(frame: str, frac, sent_wh):
    """The box a perfect model in ``frame`` writes for ``frac`` (fractions of the image), from the SENT size."""
    fx0, fy0, fx1, fy1 = frac
    sw, sh = sent_wh
    if frame in ("qwen2.5", "pixels"):
        return [round(fx0 * sw), round(fy0 * sh), round(fx1 * sw), round(fy1 * sh)]
    if frame == "norm1000":
        return [round(1000 * v) for v in frac]
    if frame == "gemini":
        return [round(1000 * fy0), round(1000 * fx0), round(1000 * fy1), round(1000 * fx1)]
    return [round(v, 3) for v in frac]


class Request:
    def __init__(self, handler: BaseHTTPRequestHandler, body: bytes):
        self.path = handler.path
        self.method = handler.command
        self.headers = dict(handler.headers.items())
        self.json = json.loads(body) if body else None
        self.image_size = None
        if self.json and "messages" in self.json:
            for part in self.json["messages"][1]["content"]:
                if part.get("type") == "image_url":
                    data = part["image_url"]["url"].split(",", 1)[1]
                    self.image_size = Image.open(io.BytesIO(base64.b64decode(data))).size


class FakeChatServer:
    """Answers each POST with the next scripted behaviour (then ``default``); counts concurrency."""

    def __init__(self):
        self.script: deque[Callable] = deque()
        self.default: Callable | None = None
        self.models = ["m"]
        self.requests: list[Request] = []
        self.active = 0
        self.max_active = 0
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                outer.requests.append(Request(self, b""))
                if self.path.endswith("/models"):
                    send_json(
                        self,
                        200,
                        {"object": "list", "data": [{"id": m, "object": "model"} for m in outer.models]},
                    )
                else:
                    send_json(self, 404, {"error": {"message": "not found"}})

            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                req = Request(self, body)
                with outer.lock:
                    outer.requests.append(req)
                    outer.active += 1
                    outer.max_active = max(outer.max_active, outer.active)
                    behaviour = outer.script.popleft() if outer.script else outer.default
                self.counted = True
                try:
                    behaviour(self, req)
                finally:
                    outer.release(self)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.httpd.fake = self
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )
        self.thread.start()

    def release(self, h: BaseHTTPRequestHandler):
        """Count a request as finished (before its answer is written, so the client cannot overtake)."""
        with self.lock:
            if getattr(h, "counted", False):
                h.counted = False
                self.active -= 1

    def posts(self) -> list[Request]:
        return [r for r in self.requests if r.method == "POST"]

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


def send_json(h: BaseHTTPRequestHandler, status: int, obj, headers: dict | None = None):
    h.server.fake.release(h)
    data = json.dumps(obj).encode()
    h.send_response(status)
    h.send_header("Content-Type", "application/json")
    h.send_header("Content-Length", str(len(data)))
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(data)


def reply(content, **kw):
    return lambda h, req: send_json(h, 200, completion(content, **kw))


def error(status: int, message: str, headers: dict | None = None):
    return lambda h, req: send_json(h, status, {"error": {"message": message, "type": "error"}}, headers)


def sleep_then(seconds: float, then):
    def run(h, req):
        time.sleep(seconds)
        try:
            then(h, req)
        except OSError:  # the client gave up and closed the connection
            pass

    return run


def drop_mid_response(h, req):
    h.send_response(200)
    h.send_header("Content-Type", "application/json")
    h.send_header("Content-Length", "1000")
    h.end_headers()
    h.wfile.write(b'{"id": "chatcmpl-test", "choices": [{"mess')
    h.wfile.flush()
    h.connection.shutdown(socket.SHUT_RDWR)
    h.close_connection = True


def trickle(h, req):
    h.send_response(200)
    h.send_header("Content-Type", "application/json")
    h.send_header("Content-Length", "100")
    h.end_headers()
    try:
        for _ in range(100):
            h.wfile.write(b" ")
            h.wfile.flush()
            time.sleep(0.05)
    except OSError:
        pass


def echo(frame: str, frac=(0.25, 0.2, 0.75, 0.9), *, check_qwen_size=True):
    def run(h, req):
        if frame == "qwen2.5" and check_qwen_size:
            assert req.image_size[0] % 28 == 0 and req.image_size[1] % 28 == 0, req.image_size
        key = "box_2d" if frame == "gemini" else "bbox_2d"
        content = json.dumps({"found": True, key: echo_values(frame, frac, req.image_size), "label": "thing"})
        send_json(h, 200, completion(content))

    return run


@pytest.fixture
def server():
    s = FakeChatServer()
    yield s
    s.close()


@pytest.fixture(autouse=True)
def no_api_key(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("REALM_TEST_KEY", raising=False)


def image(w=333, h=250, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def near(box, expected, tol):
    return all(abs(a - b) <= tol for a, b in zip(box, expected, strict=True))


# ---------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize(
    ("model", "frame_opt", "frame", "max_pixels"),
    [
        ("Qwen/Qwen2.5-VL-7B-Instruct", None, "qwen2.5", 28 * 28 * 1280),
        ("Qwen/Qwen2.5-VL-7B-Instruct", None, "qwen2.5", 28 * 28 * 40),  # downscaled by smart_resize
        ("qwen3-vl-8b-instruct", None, "norm1000", 28 * 28 * 1280),
        ("gemini-2.5-flash", None, "gemini", 28 * 28 * 1280),
        ("gpt-4o", None, "pixels", 28 * 28 * 1280),
        ("gpt-4o", None, "pixels", 20_000),  # sent downscaled: pixels of the sent image
        ("llava", "norm1", "norm1", 28 * 28 * 1280),
    ],
)
def test_box_conversion_end_to_end_per_frame(server, model, frame_opt, frame, max_pixels):
    server.models = [model]
    server.default = echo(frame)
    opts = dict(FAST, max_pixels=max_pixels) | ({"frame": frame_opt} if frame_opt else {})
    g = OpenAIGrounder(server.url, model, **opts)
    assert g.frame.value == frame
    g.check()
    img = image(333, 250)
    res = g.ground(img, "what would I use if the sun is glaring?")
    req = server.posts()[-1]
    sent_w, sent_h = req.image_size
    if frame == "qwen2.5":
        assert (sent_h, sent_w) == smart_resize(250, 333, max_pixels=max_pixels)
    elif max_pixels >= 333 * 250:
        assert (sent_w, sent_h) == (333, 250)
    else:
        assert sent_w * sent_h <= max_pixels and sent_w < 333
    assert res.found and res.error is None, res.error
    expected = (0.25 * 333, 0.2 * 250, 0.75 * 333, 0.9 * 250)
    # perfect model, rounded to its integers: off by at most half a unit of the frame
    tol = 0.5 * max(333 / sent_w, 250 / sent_h) if frame in ("qwen2.5", "pixels") else 0.5 * 333 / 1000 + 1e-9
    assert near(res.box_xyxy, expected, tol), (res.box_xyxy, expected, tol)
    assert res.extra["input_wh"] == [sent_w, sent_h] and res.extra["attempts"] == 1
    body = req.json
    assert body["model"] == model and body["temperature"] == 0.0
    assert body["response_format"]["type"] == "json_schema"
    # the text comes first (prefix caching), then the view as a JPEG (the default encoding)
    assert "glaring" in body["messages"][1]["content"][0]["text"]
    assert body["messages"][1]["content"][1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    assert "Authorization" not in req.headers  # no key in the environment: none sent


def test_api_key_sent_but_never_leaked(server, monkeypatch, caplog, capsys):
    monkeypatch.setenv("REALM_TEST_KEY", SECRET)
    caplog.set_level(logging.DEBUG)
    # The server echoes the key back in every way it can.
    server.script.extend(
        [
            error(500, f"internal error for key {SECRET}"),
            reply(json.dumps({"bbox_2d": [10, 10, 100, 100], "label": SECRET, "explanation": f"k={SECRET}"})),
            error(503, f"overloaded {SECRET}"),
            error(503, f"overloaded {SECRET}"),
            error(503, f"overloaded {SECRET}"),
            error(404, f"model m not found for {SECRET}"),
        ]
    )
    g = OpenAIGrounder(server.url, "gpt-4o", api_key_env="REALM_TEST_KEY", max_retries=2, **FAST)
    ok = g.ground(image(), "mug")
    failed = g.ground(image(), "mug")
    with pytest.raises(ModelError) as exc:
        g.ground(image(), "mug")
    assert server.posts()[0].headers["Authorization"] == f"Bearer {SECRET}"
    assert ok.found and not failed.found and "503" in failed.error
    texts = [
        repr(g),
        str(g),
        repr(vars(g)),
        repr(g.config),
        repr(ok),
        repr(failed),
        str(exc.value),
        caplog.text,
    ]
    texts += [json.dumps(ok.extra), json.dumps(failed.extra), *capsys.readouterr()]
    for t in texts:
        assert SECRET not in t
    assert "***" in ok.label and "***" in ok.raw_text


def test_retries_transient_errors_then_succeeds(server):
    server.script.extend([error(500, "boom"), drop_mid_response])
    server.default = echo("pixels")
    g = OpenAIGrounder(server.url, "gpt-4o", max_retries=2, **FAST)
    res = g.ground(image(), "mug")
    assert res.found and res.extra["attempts"] == 3 and res.extra["retries"] == 2
    assert len(server.posts()) == 3


def test_gives_up_after_max_retries_with_bounded_backoff(server):
    server.default = error(503, "model is loading")
    g = OpenAIGrounder(server.url, "gpt-4o", max_retries=2, **FAST)
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    elapsed = time.monotonic() - t0
    assert not res.found and res.box_xyxy is None
    assert "HTTP 503: model is loading" in res.error and "3 attempts" in res.error
    assert len(server.posts()) == 3
    # waits: 0.01 * (1 + u/4) then 0.02 * (1 + u/4)
    assert 0.03 <= res.extra["waited_s"] <= 0.0375 + 1e-6 and elapsed < 2.0


def test_backoff_is_exponential_capped_and_seeded():
    a = OpenAIGrounder(
        "http://127.0.0.1:9/v1", "m", backoff_base_s=0.5, backoff_max_s=3.0, jitter=0.25, seed=7
    )
    b = OpenAIGrounder(
        "http://127.0.0.1:9/v1", "m", backoff_base_s=0.5, backoff_max_s=3.0, jitter=0.25, seed=7
    )
    da = [a.backoff_delay(i) for i in range(6)]
    assert da == [b.backoff_delay(i) for i in range(6)]
    for i, d in enumerate(da):
        base = min(3.0, 0.5 * 2**i)
        assert base <= d < base * 1.25
    assert a.backoff_delay(0, retry_after=4.0) == 4.0


def test_retry_after_is_honoured(server):
    server.script.append(error(429, "rate limited", {"Retry-After": "1"}))
    server.default = echo("pixels")
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    assert res.found and res.extra["attempts"] == 2
    assert 1.0 <= time.monotonic() - t0 < 2.0 and res.extra["waited_s"] >= 1.0


def test_retry_after_beyond_the_budget_gives_up_at_once(server):
    server.default = error(429, "slow down", {"Retry-After": "30"})
    g = OpenAIGrounder(server.url, "gpt-4o", **(FAST | {"total_timeout_s": 2.0}))
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    assert time.monotonic() - t0 < 1.0 and len(server.posts()) == 1
    assert "HTTP 429" in res.error and "Retry-After" in res.error


def test_slow_server_times_out_then_retry_succeeds(server):
    server.script.append(sleep_then(1.5, echo("pixels")))
    server.default = echo("pixels")
    g = OpenAIGrounder(server.url, "gpt-4o", **(FAST | {"request_timeout_s": 0.3}))
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    assert res.found and res.extra["attempts"] == 2
    assert time.monotonic() - t0 < 1.5


def test_total_time_per_view_is_bounded(server):
    server.default = sleep_then(3.0, echo("pixels"))
    g = OpenAIGrounder(
        server.url, "gpt-4o", **(FAST | {"request_timeout_s": 0.4, "total_timeout_s": 1.0, "max_retries": 10})
    )
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    elapsed = time.monotonic() - t0
    assert not res.found and "timeout" in res.error
    assert 0.95 <= elapsed < 1.6, elapsed
    assert res.latency_s < 1.6


def test_trickling_server_is_cut_at_the_request_timeout(server):
    server.default = trickle
    g = OpenAIGrounder(server.url, "gpt-4o", **(FAST | {"request_timeout_s": 0.4, "max_retries": 0}))
    t0 = time.monotonic()
    res = g.ground(image(), "mug")
    assert not res.found and "timeout" in res.error and "1 attempt)" in res.error
    assert time.monotonic() - t0 < 1.0


def test_unreachable_server_raises_model_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    g = OpenAIGrounder(f"http://127.0.0.1:{port}/v1", "gpt-4o", **FAST)
    with pytest.raises(
        ModelError, match=r"cannot reach model server at http://127\.0\.0\.1:\d+/v1/chat/completions"
    ):
        g.ground(image(), "mug")
    with pytest.raises(ModelError, match="connection refused") as exc:
        g.check()
    assert "\n" not in str(exc.value)


def test_refused_after_first_contact_is_a_per_view_failure(server):
    server.default = echo("pixels")
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    assert g.ground(image(), "mug").found
    server.close()
    res = g.ground(image(), "mug")
    assert not res.found and "connection" in res.error and res.extra["attempts"] == 3


def test_unknown_model(server):
    server.models = ["Qwen/Qwen2.5-VL-7B-Instruct", "other"]
    server.default = error(404, "The model `gpt-5-vision` does not exist.")
    g = OpenAIGrounder(server.url, "gpt-5-vision", **FAST)
    with pytest.raises(
        ModelError,
        match=r"'gpt-5-vision' is not served at .* \(it serves: Qwen/Qwen2.5-VL-7B-Instruct, other\)",
    ):
        g.check()
    with pytest.raises(
        ModelError, match=r"404 for model 'gpt-5-vision': The model `gpt-5-vision` does not exist\."
    ):
        g.ground(image(), "mug")
    assert len(server.posts()) == 1  # a 404 is not retried
    server.script.append(error(400, "Invalid model name passed in model=gpt-5-vision"))
    with pytest.raises(ModelError, match="rejects model"):
        g.ground(image(), "mug")


def test_auth_failure_names_the_env_var_only(server, monkeypatch):
    monkeypatch.setenv("REALM_TEST_KEY", SECRET)
    server.default = error(401, "Incorrect API key provided")
    g = OpenAIGrounder(server.url, "gpt-4o", api_key_env="REALM_TEST_KEY", **FAST)
    with pytest.raises(
        ModelError, match=r"refused authentication \(HTTP 401\); \$REALM_TEST_KEY is set"
    ) as exc:
        g.ground(image(), "mug")
    assert SECRET not in str(exc.value)


def test_schema_rejection_falls_back_once_and_is_remembered(server):
    def no_schema(h, req):
        if "response_format" in req.json:
            return error(400, "response_format json_schema is not supported by this server")(h, req)
        return echo("pixels")(h, req)

    server.default = no_schema
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    r1 = g.ground(image(), "mug")
    r2 = g.ground(image(), "mug")
    assert r1.found and r2.found and r1.extra["json_schema"] is False
    assert ["response_format" in r.json for r in server.posts()] == [True, False, False]
    strict = OpenAIGrounder(server.url, "gpt-4o", use_json_schema="on", **FAST)
    r3 = strict.ground(image(), "mug")
    assert not r3.found and "HTTP 400" in r3.error and len(server.posts()) == 4
    off = OpenAIGrounder(server.url, "gpt-4o", use_json_schema=False, **FAST)
    assert off.ground(image(), "mug").found and "response_format" not in server.posts()[-1].json


def test_other_400_is_not_retried(server):
    server.default = error(400, "messages[1]: image too large")
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    res = g.ground(image(), "mug")
    assert not res.found and res.error == "HTTP 400: messages[1]: image too large (after 1 attempt)"
    assert len(server.posts()) == 1


def test_malformed_answers_become_per_view_errors(server):
    server.script.extend(
        [
            reply("I think it's somewhere on the left."),
            lambda h, req: send_json(h, 200, {"object": "chat.completion", "choices": []}),
            reply([{"type": "text", "text": '{"bbox_2d": [10, 20, 110, 120], "label": "mug"}'}]),
            reply('{"bbox_2d": [10, 20, 110, 120], "label": "mu', finish_reason="length"),
            lambda h, req: send_json(
                h,
                200,
                completion(None)
                | {"choices": [{"message": {"content": None, "refusal": "I can't help with that."}}]},
            ),
        ]
    )
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    prose, empty, parts, truncated, refusal = (g.ground(image(), "mug") for _ in range(5))
    assert not prose.found and prose.error == "no box found in reply" and prose.raw_text.startswith("I think")
    assert not empty.found and "without choices" in empty.error
    assert parts.found and parts.box_xyxy == (10.0, 20.0, 110.0, 120.0)
    assert truncated.found and truncated.extra["finish_reason"] == "length" and truncated.label == "mu"
    assert not refusal.found and "refused" in refusal.error


def test_ground_many_respects_concurrency_and_order(server):
    def slow_echo(h, req):
        time.sleep(0.15)
        w, _ = req.image_size
        send_json(h, 200, completion(json.dumps({"bbox_2d": [1, 1, w - 1, 20]})))

    server.default = slow_echo
    images = [image(100 + 10 * i, 60) for i in range(9)]
    g = OpenAIGrounder(server.url, "gpt-4o", **FAST)
    res = ground_many(g, images, "mug", concurrency=3)
    assert server.max_active == 3
    assert [r.box_xyxy[2] for r in res] == [99.0 + 10 * i for i in range(9)]
    server.max_active = 0
    g2 = OpenAIGrounder(server.url, "gpt-4o", concurrency=2, **FAST)
    assert all(r.found for r in ground_many(g2, images, "mug", concurrency=8))
    assert server.max_active == 2


def test_sync_ground_from_threads_and_inside_a_running_loop(server):
    def slow_echo(h, req):
        time.sleep(0.1)
        echo("pixels")(h, req)

    server.default = slow_echo
    g = OpenAIGrounder(server.url, "gpt-4o", concurrency=2, **FAST)
    threads = [threading.Thread(target=g.ground, args=(image(), "mug")) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert server.max_active == 2

    async def inside():
        return g.ground(image(), "mug")

    assert asyncio.run(inside()).found


def test_bad_inputs_and_options():
    with pytest.raises(ConfigError, match="image must be"):
        OpenAIGrounder("http://127.0.0.1:9", "m").ground(np.zeros((4, 4), np.uint8), "x")
    with pytest.raises(ConfigError, match="unexpected keyword argument 'retries'"):
        OpenAIGrounder("http://127.0.0.1:9", "m", retries=3)
    with pytest.raises(ConfigError, match="must be http"):
        OpenAIGrounder("ftp://host/v1", "m")
    with pytest.raises(ConfigError, match="request_timeout_s"):
        OpenAIGrounder("http://127.0.0.1:9", "m", request_timeout_s=0)
    with pytest.raises(ConfigError, match="unknown box frame"):
        OpenAIGrounder("http://127.0.0.1:9", "m", frame="xywh")


def test_chat_completions_url_forms():
    assert str(chat_completions_url("http://h:8000")) == "http://h:8000/v1/chat/completions"
    assert str(chat_completions_url("http://h:8000/v1/")) == "http://h:8000/v1/chat/completions"
    assert (
        str(chat_completions_url("https://g.example/v1beta/openai/"))
        == "https://g.example/v1beta/openai/chat/completions"
    )
    assert str(chat_completions_url("http://h/v1/chat/completions")) == "http://h/v1/chat/completions"
    g = OpenAIGrounder("http://user:pw@h:8000/v1", "m")
    assert "pw" not in repr(g) and "pw" not in g.display_url


def test_build_grounder_discovers_the_served_model(server):
    from realm.models._factory import build_grounder

    server.models = ["Qwen/Qwen2.5-VL-7B-Instruct"]
    server.default = echo("qwen2.5")
    g = build_grounder(server.url, **FAST)
    assert g.model == "Qwen/Qwen2.5-VL-7B-Instruct" and g.frame.value == "qwen2.5"
    assert g.ground(image(), "mug").found
    server.models = ["a", "b"]
    with pytest.raises(ConfigError, match=r"serves 2 models \(a, b\); name one with model="):
        build_grounder(server.url)
    assert build_grounder(server.url + "#b").model == "b"
    server.close()
    with pytest.raises(ModelError, match="cannot reach model server"):
        build_grounder(server.url)
