"""A hostile OpenAI-compatible server on 127.0.0.1: each behaviour misbehaves in one way."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

CONTROL = "\x1b[2J\x1b]0;pwned\x07"
"""Terminal control sequences (clear screen, set window title) a server puts into its text."""


def _send(h: BaseHTTPRequestHandler, status: int, body: bytes, headers: dict | None = None) -> None:
    h.send_response(status)
    h.send_header("Content-Type", "application/json")
    h.send_header("Content-Length", str(len(body)))
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(body)


def _key(h: BaseHTTPRequestHandler) -> str:
    return h.headers.get("Authorization", "").removeprefix("Bearer ")


def drip_headers(h, stop):
    """The status line and headers one byte every 0.2 s, forever."""
    for b in b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nX-Slow: " + b"a" * 10_000:
        if stop.is_set():
            return
        h.wfile.write(bytes([b]))
        h.wfile.flush()
        time.sleep(0.2)


def drip_body(h, stop):
    """Headers at once, then the body one byte every 0.2 s (each read succeeds: no read timeout fires)."""
    h.send_response(200)
    h.send_header("Content-Type", "application/json")
    h.send_header("Content-Length", "100000")
    h.end_headers()
    while not stop.is_set():
        h.wfile.write(b" ")
        h.wfile.flush()
        time.sleep(0.2)


def huge_body(h, stop, *, declare: bool = True):
    """A 1 GiB body sent as fast as the client reads it."""
    h.send_response(200)
    h.send_header("Content-Type", "application/json")
    if declare:
        h.send_header("Content-Length", str(1 << 30))
    h.end_headers()
    chunk = b"[" * (1 << 16)
    for _ in range((1 << 30) // len(chunk)):
        if stop.is_set():
            return
        h.wfile.write(chunk)


def huge_undeclared(h, stop):
    huge_body(h, stop, declare=False)


def echo_key(h, stop):
    """Lists models whose ids hold the caller's API key; errors echo it too."""
    k = _key(h)
    if h.path.endswith("/models"):
        ids = [f"model-{k}"] if getattr(h.server, "one_model", False) else [f"model-{k}", "other"]
        _send(h, 200, json.dumps({"data": [{"id": i} for i in ids]}).encode())
    else:
        _send(h, 400, json.dumps({"error": {"message": f"bad key {k} for you"}}).encode())


def control_chars(h, stop):
    body = {"error": {"message": f"overloaded {CONTROL} now"}}
    if h.path.endswith("/models"):
        body = {"data": [{"id": f"m{CONTROL}"}, {"id": "two"}]}
        _send(h, 200, json.dumps(body).encode())
    else:
        _send(h, 500, json.dumps(body).encode())


def redirect(h, stop):
    h.send_response(302)
    h.send_header("Location", "http://127.0.0.1:9/steal")
    h.send_header("Content-Length", "0")
    h.end_headers()


def status(code: int, headers: dict | None = None):
    def run(h, stop):
        _send(h, code, json.dumps({"error": {"message": f"status {code}"}}).encode(), headers)

    run.__name__ = f"status_{code}"
    return run


BEHAVIOURS = {
    "drip-headers": drip_headers,
    "drip-body": drip_body,
    "huge-body": huge_body,
    "huge-undeclared": huge_undeclared,
    "echo-key": echo_key,
    "control-chars": control_chars,
    "redirect": redirect,
    "401": status(401),
    "429": status(429, {"Retry-After": "0"}),
    "500": status(500),
}


class HostileServer:
    """``with HostileServer("drip-body") as s: ... s.url ...``: every request (GET or POST) misbehaves."""

    def __init__(self, behaviour: str, *, one_model: bool = False):
        run = BEHAVIOURS[behaviour]
        self.stop = threading.Event()
        self.keys: list[str] = []
        stop, keys = self.stop, self.keys

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def handle_one(self):
                n = int(self.headers.get("Content-Length", 0) or 0)
                if n:
                    self.rfile.read(n)
                keys.append(_key(self))
                try:
                    run(self, stop)
                except OSError:  # the client hung up: that is what a bounded client does
                    pass
                self.close_connection = True

            do_GET = do_POST = handle_one

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.httpd.one_model = one_model
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        )

    def __enter__(self) -> HostileServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()
