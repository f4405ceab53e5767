"""The one bounded HTTP transport of realm's model clients.

Every call is bounded: a connect timeout, a total deadline for the whole call (headers and body, however
slowly a server drips them) and a cap on the body's size. Nothing a server sends reaches a message
unescaped: :func:`clean` redacts the API key and escapes control characters (terminal escape sequences)
in any text echoed from a server. Redirects are not followed (the key is never sent to another host).
TLS uses ``SSL_CERT_FILE`` / ``SSL_CERT_DIR`` when set (the system trust store variables), else certifi's
bundle. API keys come from the environment through :func:`api_key_from_env`: surrounding whitespace
(a trailing newline from ``$(cat key)``) is stripped, and a key with non-ASCII or control characters
is refused with a one-line error.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import errno
import os
import re
import ssl
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import httpx

from realm._util import escape_control
from realm.errors import ConfigError

CONNECT_TIMEOUT_S = 5.0
"""Default limit of opening the TCP/TLS connection (seconds)."""
DEADLINE_S = 30.0
"""Default limit of one whole call, from connecting to the last byte of the body (seconds)."""
MAX_BODY_BYTES = 8 << 20
"""Bodies larger than this are not read (no model reply is that long)."""
MAX_ECHO_CHARS = 200
"""Server text put into a message is cut to this many characters."""
REDACTED = "***"
"""What an API key found in server text is replaced by."""
_MIN_SECRET_CHARS = 4
"""Shorter keys are not searched for in text (they would match by chance)."""
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


class HttpFailure(Exception):
    """A call that did not produce a complete answer; ``kind`` says why, ``str()`` is one safe line."""

    def __init__(self, kind: Literal["connect", "timeout", "dropped", "too_large", "other"], message: str):
        self.kind = kind
        super().__init__(message)


@dataclass(frozen=True)
class Reply:
    """A complete HTTP answer (its body read in full, at most ``max_bytes``)."""

    status: int
    headers: httpx.Headers
    body: bytes

    def text(self) -> str:
        return self.body.decode("utf-8", errors="replace")


def api_key_from_env(env: str | None) -> str | None:
    """The API key in the environment variable ``env``, stripped; None when unset or blank.

    Raises :class:`ConfigError` (naming the variable, never the value) when the key holds non-ASCII or
    control characters, which an HTTP header cannot carry.
    """
    if not env:
        return None
    key = os.environ.get(env, "").strip()
    if not key:
        return None
    if not key.isascii() or _CONTROL.search(key) or " " in key:
        raise ConfigError(
            f"${env} holds non-ASCII, space or control characters; an API key is printable ASCII"
        )
    return key


def clean(text: str, secrets: Iterable[str | None] = (), *, limit: int = MAX_ECHO_CHARS) -> str:
    """``text`` from a server made safe to print: every secret replaced by ``***``, whitespace runs
    collapsed, control characters escaped (``\\x1b``), cut to ``limit`` characters."""
    for s in secrets:
        if s and len(s) >= _MIN_SECRET_CHARS:
            text = text.replace(s, REDACTED)
    text = escape_control(" ".join(text.split()))
    return text if len(text) <= limit else text[: limit - 3] + "..."


_ssl_lock = threading.Lock()
_ssl_cache: dict[tuple[str | None, str | None], ssl.SSLContext] = {}


def ssl_context() -> ssl.SSLContext:
    """The TLS context of every call: ``SSL_CERT_FILE`` / ``SSL_CERT_DIR`` when set, else certifi's CA
    bundle (httpx's default). Cached per setting (building one costs ~50 ms)."""
    cafile = os.environ.get("SSL_CERT_FILE") or None
    capath = os.environ.get("SSL_CERT_DIR") or None
    with _ssl_lock:
        ctx = _ssl_cache.get((cafile, capath))
        if ctx is not None:
            return ctx
        if cafile is not None and not os.path.isfile(cafile):
            raise ConfigError(f"SSL_CERT_FILE={cafile} is not a file")
        if capath is not None and not os.path.isdir(capath):
            raise ConfigError(f"SSL_CERT_DIR={capath} is not a folder")
        try:
            if cafile or capath:
                ctx = ssl.create_default_context(cafile=cafile, capath=capath)
            else:
                try:
                    import certifi

                    ctx = ssl.create_default_context(cafile=certifi.where())
                except ImportError:  # pragma: no cover - certifi ships with httpx
                    ctx = ssl.create_default_context()
        except ssl.SSLError as e:
            raise ConfigError(f"cannot load the CA certificates of SSL_CERT_FILE/SSL_CERT_DIR: {e}") from None
        _ssl_cache[(cafile, capath)] = ctx
        return ctx


def timeout(limit_s: float, connect_s: float = CONNECT_TIMEOUT_S) -> httpx.Timeout:
    """httpx per-operation timeouts under a call deadline of ``limit_s`` (connect capped by it)."""
    return httpx.Timeout(limit_s, connect=min(connect_s, limit_s))


def async_client(
    *, deadline_s: float = DEADLINE_S, connect_s: float = CONNECT_TIMEOUT_S
) -> httpx.AsyncClient:
    """An async client with realm's transport settings (TLS per :func:`ssl_context`, no redirects)."""
    return httpx.AsyncClient(
        timeout=timeout(deadline_s, connect_s), verify=ssl_context(), trust_env=True, follow_redirects=False
    )


def connect_reason(exc: Exception) -> str:
    """A short safe reason for a failed connection (the exception and its causes are looked at)."""
    parts: list[str] = []
    e: BaseException | None = exc
    seen = 0
    while e is not None and seen < 8:
        parts.append(f"{e} {getattr(e, 'errno', '')}")
        if isinstance(e, ConnectionRefusedError) or getattr(e, "errno", None) == errno.ECONNREFUSED:
            return "connection refused"
        e, seen = e.__cause__ or e.__context__, seen + 1
    text = " ".join(parts).lower()
    if "refused" in text:
        return "connection refused"
    if "name or service" in text or "nodename" in text or "getaddrinfo" in text or "resolve" in text:
        return "host name not found"
    if "certificate" in text or "ssl" in text:
        return f"TLS failed ({type(exc).__name__})"
    return f"connection failed ({type(exc).__name__})"


async def afetch(
    client: httpx.AsyncClient,
    method: str,
    url: str | httpx.URL,
    *,
    deadline_s: float = DEADLINE_S,
    connect_s: float = CONNECT_TIMEOUT_S,
    max_bytes: int = MAX_BODY_BYTES,
    headers: dict[str, str] | None = None,
    json: Any = None,
) -> Reply:
    """One request on ``client``, its whole answer within ``deadline_s`` and ``max_bytes``; raises
    :class:`HttpFailure` otherwise (messages hold no server text)."""
    if not deadline_s > 0:
        raise HttpFailure("timeout", "no time left for the request")
    try:
        async with asyncio.timeout(deadline_s):
            async with client.stream(
                method, url, json=json, headers=headers, timeout=timeout(deadline_s, connect_s)
            ) as resp:
                declared = resp.headers.get("content-length", "")
                if declared.isdigit() and int(declared) > max_bytes:
                    raise HttpFailure(
                        "too_large", f"server answer of {declared} bytes exceeds {max_bytes} bytes"
                    )
                body = bytearray()
                async for chunk in resp.aiter_bytes():
                    body += chunk
                    if len(body) > max_bytes:
                        raise HttpFailure("too_large", f"server answer exceeds {max_bytes} bytes")
                return Reply(resp.status_code, resp.headers, bytes(body))
    except TimeoutError:
        raise HttpFailure("timeout", f"timeout: no complete answer within {deadline_s:.2f} s") from None
    except httpx.ConnectError as e:
        raise HttpFailure("connect", connect_reason(e)) from None
    except httpx.TimeoutException as e:
        raise HttpFailure("timeout", f"timeout ({type(e).__name__}) after {deadline_s:.2f} s") from None
    except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError, httpx.NetworkError) as e:
        raise HttpFailure("dropped", f"connection dropped ({type(e).__name__})") from None
    except httpx.HTTPError as e:
        raise HttpFailure("other", f"HTTP failure ({type(e).__name__})") from None


def fetch(method: str, url: str | httpx.URL, **options: Any) -> Reply:
    """Blocking :func:`afetch` on a fresh client (run on its own thread when an event loop is running);
    ``options`` are afetch's keywords."""

    async def run() -> Reply:
        deadline_s = options.get("deadline_s", DEADLINE_S)
        connect_s = options.get("connect_s", CONNECT_TIMEOUT_S)
        async with async_client(deadline_s=deadline_s, connect_s=connect_s) as client:
            return await afetch(client, method, url, **options)

    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(run())
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, run()).result()
