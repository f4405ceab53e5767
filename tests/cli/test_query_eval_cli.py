"""``realm query`` and ``realm eval`` end to end through the CLI on a tiny synthetic scene.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading the
scene's ground truth; at p = 0 the grounder names the queried object whenever it is visible.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from realm.cli import main


@pytest.fixture(scope="module")
def world(tiny_synth_world):
    root, scene, field = tiny_synth_world
    prompts = json.loads((scene / "prompts.json").read_text())
    return root, scene, field, prompts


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
