"""The README's Python example runs as written (in a temporary folder); on the scene and field it makes,
``realm query`` and ``realm eval`` run end to end through the CLI, and the edit CLI's query mode works
with an HTTP grounder (a local fake OpenAI-compatible server) and the simulated segmenter.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md) or a fake server: evaluation
tools, not real models; at p = 0 the simulated grounder names the queried object whenever it is visible.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from realm.cli import main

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
    # (3D IoU over Gaussians, precision) of each mask; the book lies flat on the table and the simulated
    # masks give much of its top face to the table in many views, so the coarse mask (no local stage)
    # leaves those ambiguous Gaussians to no object: measured (0.46, 0.97); the apple (local stage) 0.84
    for r, name, least in ((apple, "green_apple", 0.75), (book, "purple_book", 0.4)):
        assert r.found and r.mask3d.shape == (n,)
        want = gt == inst[name]
        assert (want & r.mask3d).sum() / (want | r.mask3d).sum() > least, name
        assert (want & r.mask3d).sum() / r.mask3d.sum() > 0.9, name
    assert book.local_answers == [] and book.config["use_local"] is False  # the call's own config
    assert agent.engine.cfg.use_local is True  # ... did not change the agent's
    removed = read_ply(where / "room_edit" / "edited.ply")
    assert removed.num_gaussians == n - int(apple.mask3d.sum())
    assert (where / "room_field" / "field.json").is_file()


def _grounding_reply(body: dict) -> str:
    """A fake MLLM: the box of the centre of the sent image (pixel frame), or 'not found' for text."""
    import importlib.util

    # the suite's root conftest by path: a bare `import conftest` may find another folder's conftest
    spec = importlib.util.spec_from_file_location("_root_conftest", Path(__file__).parents[1] / "conftest.py")
    assert spec is not None and spec.loader is not None
    root_conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(root_conftest)
    sent_image_size = root_conftest.sent_image_size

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


@pytest.fixture(scope="module")
def world(readme_run):
    """The README's scene and identity field (a small synthetic scene, 32 training views, 200 field
    steps), shared with the CLI tests below: (folder, scene, field, prompts)."""
    where, _ = readme_run
    scene = where / "room"
    prompts = json.loads((scene / "prompts.json").read_text())
    return where, scene, where / "room_field", prompts


def test_query_writes_mask_ply_overlays_and_result(world, capsys):
    from realm.scene import load_scene, read_ply

    root, scene, field, prompts = world
    name = next(iter(prompts))
    sentence = prompts[name]["explicit"][0]
    out = root / "q"
    assert (
        main(["query", str(scene), sentence, "--field", str(field), "--mllm", "sim:p=0", "--out", str(out)])
        == 0
    )
    said = capsys.readouterr()
    assert "SIMULATED" in said.err and "target id" in said.out  # status on stderr, the answer on stdout
    n = load_scene(scene).gaussians.num_gaussians
    mask = np.load(out / "mask3d.npy")
    assert mask.shape == (n,) and mask.dtype == bool and 0 < mask.sum() < n
    obj = read_ply(out / "object.ply")
    assert obj.num_gaussians == int(mask.sum())
    assert (out / "overlays.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = json.loads((out / "result.json").read_text())
    assert r["found"] is True and r["query"] == sentence and r["mask_gaussians"] == int(mask.sum())
    assert r["votes"][str(r["target_id"])] == max(r["votes"].values())
    assert len(r["global_answers"]) == len(r["global_views"]) >= 1
    for a in r["global_answers"]:
        assert set(a) >= {"view", "found", "box_xyxy", "label", "rationale", "id", "score"}
    t = r["timings_s"]
    assert t["ours_total"] > 0 and t["mllm_total"] >= 0
    # result.json rounds each timing to 0.1 ms
    assert abs(t["total"] - t["ours_total"] - t["mllm_total"] - t["sam_total"] - t.get("oracle_gt", 0)) < 5e-4
    assert r["models"]["simulated"] is True


def test_query_not_in_the_scene_is_not_found_not_an_error(world, capsys):
    root, scene, field, _ = world
    out = root / "none"
    assert (
        main(
            [
                "query",
                str(scene),
                "the grand piano",
                "--field",
                str(field),
                "--mllm",
                "sim:p=0",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    said = capsys.readouterr()
    assert "not found" in said.out + said.err
    r = json.loads((out / "result.json").read_text())
    assert r["found"] is False and r["target_id"] is None and not np.load(out / "mask3d.npy").any()


def test_query_with_a_missing_field_is_a_one_line_error(world, capsys):
    root, scene, _, _ = world
    assert (
        main(["query", str(scene), "the mug", "--field", str(root / "nope"), "--out", str(root / "x")]) == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0], err
    assert not (root / "x" / "result.json").exists()


def test_eval_scores_every_explicit_query(world, capsys):
    root, scene, field, prompts = world
    out = root / "eval"
    args = [
        "eval",
        str(scene),
        "--field",
        str(field),
        "--mllm",
        "sim:p=0",
        "--kind",
        "explicit",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    said = capsys.readouterr()
    assert "mIoU" in said.out and "query 1/" in said.err  # not a terminal: one progress line per query
    d = json.loads((out / "eval.json").read_text())
    text = (out / "eval.md").read_text()
    assert "mIoU" in text and d["models"]["simulated"] is True
    assert all(q["kind"] == "explicit" for q in d["queries"]) and len(d["queries"]) >= 3
    found = [q for q in d["queries"] if q["found"]]
    assert len(found) >= len(d["queries"]) - 1
    assert np.mean([q["miou"] for q in found]) > 0.6, [q["miou"] for q in d["queries"]]
    # the LERF-Mask protocol: per object over its views, then over objects
    assert d["miou"] == pytest.approx(np.mean([o["miou"] for o in d["objects"]]))
    assert 0.0 < d["miou"] <= 1.0 and 0.0 < d["mbiou"] <= 1.0


def _docstring_block() -> str:
    import realm

    doc = realm.__doc__ or ""
    body = doc[doc.index("::\n") + 3 :].split("\n\n(run as written")[0]
    return "\n".join(line[4:] for line in body.splitlines())


def test_package_docstring_example_runs_as_written(readme_run):
    """The example of ``realm.__doc__`` on a copy of the README's synthetic scene."""
    import os
    import shutil

    where, _ = readme_run
    here = where / "docstring"
    shutil.copytree(where / "room", here / "room")
    cwd = os.getcwd()
    os.chdir(here)
    try:
        ns: dict = {}
        exec(compile(_docstring_block(), "realm.__doc__", "exec"), ns)  # noqa: S102
    finally:
        os.chdir(cwd)
    assert ns["result"].found and ns["edited"].scene.num_gaussians < ns["agent"].scene.num_gaussians


def test_readme_contributing_and_all_agree_on_the_front_door():
    import realm

    names = set(realm.__all__) - {"__version__"}
    readme = README.read_text()
    para = readme[readme.index("The front door is `realm.__all__`") :].split("\n\n")[0]
    contributing = (README.parent / "CONTRIBUTING.md").read_text()
    row = next(line for line in contributing.splitlines() if line.startswith("| a new public name"))
    for text in (para, row):
        assert set(re.findall(r"`realm\.(\w+)`", text)) - {"__all__"} == names, text
    assert all(hasattr(realm, n) for n in names)
