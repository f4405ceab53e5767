"""Hostile model servers: every network path of realm ends within its documented deadline, reads at most
its body cap, never prints the API key and escapes the control characters a server sends."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _server import CONTROL, HostileServer

from realm.errors import ConfigError, ModelError, RealmError
from realm.models import _factory, _http

KEY = "sk-hostile-0123456789"
DEADLINE_S = 1.0
"""The deadline the tests give each call (the documented defaults are longer)."""
SLACK_S = 1.5
"""Allowed overrun of a deadline on a busy 2-core machine (thread start-up, connection close)."""


@pytest.fixture(autouse=True)
def _key_and_short_deadlines(monkeypatch):
    monkeypatch.setenv("REALM_HOSTILE_KEY", KEY)
    monkeypatch.setattr(_factory, "DISCOVER_TIMEOUT_S", DEADLINE_S)


def _assert_safe(message: str) -> None:
    assert KEY not in message
    assert "\x1b" not in message and "\x07" not in message
    assert "\n" not in message


DISCOVERY = {
    "drip-headers": (ModelError, "timeout"),
    "drip-body": (ModelError, "timeout"),
    "huge-body": (ModelError, "exceeds"),
    "huge-undeclared": (ModelError, "exceeds"),
    "echo-key": (ConfigError, "serves 2 models"),
    "control-chars": (ConfigError, "serves 2 models"),
    "redirect": (ConfigError, "HTTP 302"),
    "401": (ModelError, "refused authentication"),
    "429": (ConfigError, "HTTP 429"),
    "500": (ConfigError, "HTTP 500"),
}


@pytest.mark.parametrize("behaviour", sorted(DISCOVERY))
def test_model_discovery_is_bounded_and_safe(behaviour):
    error, phrase = DISCOVERY[behaviour]
    with HostileServer(behaviour) as s:
        t0 = time.monotonic()
        with pytest.raises(error) as e:
            _factory.build_grounder(s.url, api_key_env="REALM_HOSTILE_KEY")
        elapsed = time.monotonic() - t0
    assert elapsed < DEADLINE_S + SLACK_S, elapsed
    msg = str(e.value)
    assert phrase in msg, msg
    _assert_safe(msg)
    if behaviour == "control-chars":
        assert "\\x1b" in msg
    if behaviour == "echo-key":
        assert "***" in msg


def test_a_model_id_holding_the_key_is_refused():
    with HostileServer("echo-key", one_model=True) as s:
        with pytest.raises(ConfigError, match="holding the API key") as e:
            _factory.build_grounder(s.url, api_key_env="REALM_HOSTILE_KEY")
    _assert_safe(str(e.value))


GROUNDING = {
    "drip-headers": "timeout",
    "drip-body": "timeout",
    "huge-body": "exceeds",
    "huge-undeclared": "exceeds",
    "echo-key": "***",
    "control-chars": "\\x1b",
    "redirect": "HTTP 302",
    "429": "HTTP 429",
    "500": "HTTP 500",
}


def _grounder(url: str):
    from realm.models._openai import OpenAIGrounder

    return OpenAIGrounder(
        url,
        "m",
        api_key_env="REALM_HOSTILE_KEY",
        request_timeout_s=DEADLINE_S,
        total_timeout_s=DEADLINE_S,
        max_retries=1,
        backoff_base_s=0.01,
    )


@pytest.mark.parametrize("behaviour", sorted(GROUNDING))
def test_grounding_request_is_bounded_and_safe(behaviour):
    with HostileServer(behaviour) as s:
        g = _grounder(s.url)
        t0 = time.monotonic()
        answer = g.ground(np.zeros((28, 28, 3), np.uint8), "the mug")
        elapsed = time.monotonic() - t0
    assert elapsed < DEADLINE_S + SLACK_S, elapsed
    assert answer.found is False and GROUNDING[behaviour] in answer.error, answer.error
    _assert_safe(answer.error)
    assert KEY not in repr(answer)


def test_grounding_401_is_a_one_line_model_error():
    with HostileServer("401") as s:
        with pytest.raises(
            ModelError, match=r"refused authentication \(HTTP 401\); \$REALM_HOSTILE_KEY is set"
        ):
            _grounder(s.url).ground(np.zeros((28, 28, 3), np.uint8), "x")


@pytest.mark.parametrize("behaviour", ["drip-headers", "drip-body", "huge-body"])
def test_server_check_is_bounded(behaviour):
    with HostileServer(behaviour) as s:
        t0 = time.monotonic()
        with pytest.raises(ModelError) as e:
            _grounder(s.url).check()
        assert time.monotonic() - t0 < DEADLINE_S + SLACK_S
    _assert_safe(str(e.value))


def test_keys_are_stripped_and_checked(monkeypatch):
    monkeypatch.setenv("REALM_HOSTILE_KEY", KEY + "\n")
    with HostileServer("echo-key", one_model=False) as s:
        with pytest.raises(ConfigError):
            _factory.build_grounder(s.url, api_key_env="REALM_HOSTILE_KEY")
        assert s.keys == [KEY]  # sent without the trailing newline
    monkeypatch.setenv("REALM_HOSTILE_KEY", "sk-caf\u00e9-secret")
    with pytest.raises(ConfigError, match=r"\$REALM_HOSTILE_KEY holds non-ASCII") as e:
        _factory.build_grounder("http://127.0.0.1:9/v1", api_key_env="REALM_HOSTILE_KEY")
    assert "secret" not in str(e.value)


def test_system_trust_store_variables_are_honoured(monkeypatch, tmp_path):
    import certifi

    monkeypatch.delenv("SSL_CERT_DIR", raising=False)
    monkeypatch.setenv("SSL_CERT_FILE", str(tmp_path / "missing.pem"))
    with pytest.raises(ConfigError, match="SSL_CERT_FILE=.*missing.pem is not a file"):
        _http.ssl_context()
    bundle = tmp_path / "one.pem"
    text = open(certifi.where()).read()
    bundle.write_text(text[: text.index("-----END CERTIFICATE-----") + 26])  # the first CA only
    monkeypatch.setenv("SSL_CERT_FILE", str(bundle))
    assert len(_http.ssl_context().get_ca_certs()) == 1
    monkeypatch.delenv("SSL_CERT_FILE")
    assert len(_http.ssl_context().get_ca_certs()) > 1


def test_slow_drip_ends_a_realm_command_within_its_deadline(tmp_path):
    import torch
    from _broken import N_GAUSSIANS, write_base
    from _cli import assert_clean_failure, run_cli

    from realm.field import IdentityField

    scene = write_base(tmp_path / "scene")
    IdentityField(torch.randn(N_GAUSSIANS, 4), torch.randn(3, 4), torch.zeros(3)).save(tmp_path / "field")
    with HostileServer("drip-body") as s:
        t0 = time.monotonic()
        ran = run_cli(
            [
                "lmseg",
                scene,
                "the mug",
                "--field",
                tmp_path / "field",
                "--mllm",
                s.url,
                "--sam",
                tmp_path / "sam",
                "--api-key-env",
                "REALM_HOSTILE_KEY",
                "--out",
                tmp_path / "out.png",
                "--device",
                "cpu",
            ]
        )
        elapsed = time.monotonic() - t0
    assert_clean_failure(ran, "lmseg", expect="timeout", culprit="/v1/models")
    assert elapsed < DEADLINE_S + SLACK_S + 2.0, elapsed  # + loading the scene and field
    assert not (tmp_path / "out.png").exists()


def test_http_failures_are_realm_errors():
    assert issubclass(ModelError, RealmError) and issubclass(ConfigError, RealmError)
    assert _http.clean(f"a {CONTROL} {KEY}", [KEY]) == "a \\x1b[2J\\x1b]0;pwned\\x07 ***"


def test_recolour_says_when_it_fell_back_to_the_builtin_rules(tmp_path):
    from _broken import N_GAUSSIANS, write_base
    from _cli import run_cli

    scene = write_base(tmp_path / "scene")
    np.save(tmp_path / "m.npy", np.arange(N_GAUSSIANS) < 10)
    with HostileServer("control-chars") as s:
        ran = run_cli(
            [
                "edit",
                "style",
                scene,
                "--mask",
                tmp_path / "m.npy",
                "--instruction",
                "make it gold",
                "--mllm",
                s.url + "#m",
                "--out",
                tmp_path / "out",
                "--views",
                "1",
                "--resolution",
                "16",
                "--device",
                "cpu",
                "--backend",
                "torch",
            ]
        )
    assert ran.rc == 0, ran.err
    note = [ln for ln in ran.err.splitlines() if "recolour parser failed" in ln]
    assert len(note) == 1 and "used the builtin rules" in note[0], ran.err
    _assert_safe(note[0])
