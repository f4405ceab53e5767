"""Suite-wide test settings."""

import pytest
import torch

# The suite runs as `pytest -n 2` on 2 cores: one torch thread per worker avoids oversubscription,
# which makes many medium-sized CPU ops 5-100x slower on a busy machine.
torch.set_num_threads(1)

SLOWEST_FILES = (
    "tests/agent/test_query.py",
    "tests/bench/test_accuracy_quick.py",
    "tests/field/test_identity_field.py",
    "tests/cli/test_readme_python.py",
    "tests/exec/test_dataset.py",
    "tests/agent/test_sets.py",
    "tests/field/test_synth_quality.py",
    "tests/field/test_association_density.py",
    "tests/hostile/test_outputs.py",
    "tests/sim/test_trained_track.py",
)
"""The suite's slowest files, slowest first (each tens of seconds to minutes on 2 idle cores). Under
``-n 2 --dist loadfile`` they are handed out first: xdist's own order (most tests first) left them, with
few tests each, to the end, where one worker ran them while the other sat idle."""


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Hand out the files in collection order (see :func:`pytest_collection_modifyitems`); xdist's
    default scheduler is kept (None)."""
    config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    """In an xdist worker, collect :data:`SLOWEST_FILES` first (in that order), the rest as usual; the
    order within a file is unchanged. Every worker sorts the same way, so their collections agree."""
    if not hasattr(config, "workerinput"):
        return
    rank = {f: i for i, f in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))


class FakeOpenAIServer:
    """A local OpenAI-compatible server on 127.0.0.1 (free port): GET .../models lists ``model``; POST
    .../chat/completions answers ``reply(request_json) -> content text``. Every request is kept."""

    def __init__(self, reply, *, model: str = "fake-vlm"):
        import json
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.reply = reply
        self.model = model
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def _send(self, status: int, obj) -> None:
                body = json.dumps(obj).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):  # noqa: N802
                if self.path.endswith("/models"):
                    self._send(200, {"object": "list", "data": [{"id": server.model, "object": "model"}]})
                else:
                    self._send(404, {"error": {"message": "not found"}})

            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
                server.requests.append(
                    {"path": self.path, "json": body, "auth": self.headers.get("Authorization")}
                )
                content = server.reply(body)
                choice = {
                    "index": 0,
                    "message": {"role": "assistant", "content": content},
                    "finish_reason": "stop",
                }
                self._send(
                    200, {"id": "x", "object": "chat.completion", "model": server.model, "choices": [choice]}
                )

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def sent_image_size(body: dict) -> tuple[int, int] | None:
    """(width, height) of the image a chat request carries, or None for a text-only request."""
    import base64
    import io

    from PIL import Image

    for message in body.get("messages", []):
        content = message.get("content")
        for part in content if isinstance(content, list) else []:
            if part.get("type") == "image_url":
                data = part["image_url"]["url"].split(",", 1)[1]
                return Image.open(io.BytesIO(base64.b64decode(data))).size
    return None


@pytest.fixture
def fake_openai():
    """``fake_openai(reply, model=...)`` starts a :class:`FakeOpenAIServer` (closed after the test)."""
    servers: list[FakeOpenAIServer] = []

    def start(reply, **kw) -> FakeOpenAIServer:
        servers.append(FakeOpenAIServer(reply, **kw))
        return servers[-1]

    yield start
    for s in servers:
        s.close()


@pytest.fixture(scope="session")
def tiny_synth_world(tmp_path_factory):
    """(root, scene, field): a tiny synthetic scene (small preset, seed 1, 4 objects in two look-alike
    pairs, 32 training views) and its identity field from SIMULATED masks, built once per session for
    the tests that run queries end to end."""
    from realm.field import LiftConfig
    from realm.field._build import build_field
    from realm.sim import SynthConfig, generate_scene, write_scene

    root = tmp_path_factory.mktemp("tiny_synth")
    scene = root / "scene"
    cfg = SynthConfig.preset("small", seed=1, num_objects=4, num_train_views=32, num_test_views=3)
    write_scene(generate_scene(cfg), scene, device="cpu", render_backend="torch", progress=False)
    field = root / "field"
    build_field(
        scene,
        "sim:seed=0",
        field,
        lift=LiftConfig(max_side=160),
        device="cpu",
        backend="torch",
        progress=False,
        log=lambda s: None,
    )
    return root, scene, field
