"""The README's Python example runs as written (in a temporary folder), and the edit CLI's query mode
works with an HTTP grounder (a local fake OpenAI-compatible server) and the simulated segmenter.

Every 2D model here is SIMULATED (realm.sim) or a fake server: evaluation tools, not real models.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def _python_block() -> str:
    text = README.read_text()
    section = text[text.index("## Python") :]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m is not None, "README has no python block under '## Python'"
    return m.group(1)


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """Run the README block in a fresh folder; returns (folder, its namespace)."""
    import os

    where = tmp_path_factory.mktemp("readme")
    cwd = os.getcwd()
    os.chdir(where)
    try:
        namespace: dict = {}
        exec(compile(_python_block(), str(README), "exec"), namespace)  # noqa: S102
    finally:
        os.chdir(cwd)
    return where, namespace


def test_readme_python_example_runs_as_written(readme_run):
    from realm.scene import read_ply

    where, ns = readme_run
    apple, book, agent = ns["apple"], ns["book"], ns["agent"]
    n = agent.scene.num_gaussians
    gt = np.load(where / "room" / "gaussian_ids.npy")
    inst = {i["name"]: i["id"] for i in json.loads((where / "room" / "instances.json").read_text())}
    for r, name in ((apple, "green_apple"), (book, "purple_book")):
        assert r.found and r.mask3d.shape == (n,)
        want = gt == inst[name]
        assert (want & r.mask3d).sum() / (want | r.mask3d).sum() > 0.5, name
    assert book.local_answers == [] and book.config["use_local"] is False  # the call's own config
    assert agent.engine.cfg.use_local is True  # ... did not change the agent's
    removed = read_ply(where / "room_edit" / "edited.ply")
    assert removed.num_gaussians == n - int(apple.mask3d.sum())
    assert (where / "room_field" / "field.json").is_file()


def _grounding_reply(body: dict) -> str:
    """A fake MLLM: the box of the centre of the sent image (pixel frame), or 'not found' for text."""
    from conftest import sent_image_size

    size = sent_image_size(body)
    if size is None:
        return "no"
    w, h = size
    return json.dumps(
        {"bbox_2d": [int(0.3 * w), int(0.3 * h), int(0.7 * w), int(0.7 * h)], "label": "object"}
    )


def test_edit_remove_query_mode_with_an_http_grounder_and_the_simulated_segmenter(
    readme_run, fake_openai, capsys
):
    from realm.cli import main
    from realm.scene import read_ply

    where, ns = readme_run
    server = fake_openai(_grounding_reply, model="fake-vlm")
    out = where / "edit_http"
    args = ["edit", "remove", str(where / "room"), "--query", "the green apple", "--field"]
    args += [str(where / "room_field"), "--mllm", server.url, "--sam", "sim", "--out", str(out)]
    args += ["--device", "cpu"]
    assert main(args) == 0, capsys.readouterr().err
    rec = json.loads((out / "edit.json").read_text())
    assert rec["target"]["kind"] == "query" and rec["target"]["sam"] == "sim"
    assert rec["target"]["mllm"] == server.url and rec["removed_count"] > 0
    n = ns["agent"].scene.num_gaussians
    assert read_ply(out / "edited.ply").num_gaussians == n - rec["removed_count"]
    posts = [r for r in server.requests if r["path"].endswith("/chat/completions")]
    assert posts and all(r["json"]["model"] == "fake-vlm" for r in posts)  # the discovered model
    # a real grounder without a segmenter is refused with one line
    assert main(args[:-6] + ["--out", str(where / "nope"), "--device", "cpu"]) == 1
    assert "needs a segmenter" in capsys.readouterr().err
