"""Rendered behaviour of edits on the hand-made scene (64 x 48 px, torch renderer on CPU): changes stay
inside the target's footprint, occluders in front survive, removal shows what was behind, written
outputs load back, and the CLI runs end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _edit_scene import OCCLUDER, TARGET, TARGET_RGB, WALL_RGB, assert_untouched, make_scene

from realm.edit import load_mask, recolour, remove, replace, write_edit
from realm.render import render
from realm.scene import GaussianScene, read_ply

CHANGED = 1e-5
"""A pixel differs when some channel changed by more than this."""
DILATE_PX = 2
"""Tolerance band around a footprint (pixels)."""


def _dilate(m: torch.Tensor, px: int) -> torch.Tensor:
    """(C, H, W) bool -> dilated by a (2px+1)^2 square."""
    f = torch.nn.functional.max_pool2d(m.float()[:, None], 2 * px + 1, stride=1, padding=px)
    return f[:, 0] > 0


def _render(scene: GaussianScene, cams, masks: list[torch.Tensor]):
    feats = torch.stack([m.float() for m in masks], 1) if masks else None
    with torch.no_grad():
        out = render(scene, cams, features=feats, depth="none")
    return out.colors, (out.features if feats is not None else None)


@pytest.fixture(scope="module")
def base(scene, cameras):
    ids = scene.attributes["instance_id"]
    colors, feats = _render(scene, cameras, [ids == TARGET, ids == OCCLUDER])
    return {"colors": colors, "target_w": feats[..., 0], "occluder_w": feats[..., 1]}


def _changed(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().amax(-1) > CHANGED


def _check_only_inside(before, after, footprint):
    changed = _changed(before, after)
    assert bool(changed.any()), "the edit changed nothing"
    outside = changed & ~_dilate(footprint, DILATE_PX)
    assert int(outside.sum()) == 0, f"{int(outside.sum())} pixels changed outside the target's footprint"


def _check_occluder_kept(before, after, base):
    """Where the occluder covers the target, a pixel can change at most by the light that passes the
    occluder (transmittance 1 - w): colours differ by at most 1 per channel."""
    front = (base["occluder_w"] > 0.9) & (base["target_w"] > 0)
    assert int(front.sum()) > 50
    diff = (after - before).abs().amax(-1)[front]
    assert bool((diff <= (1 - base["occluder_w"][front]) + 1e-4).all()), float(diff.max())


def test_setup_has_an_occluded_target(base):
    alone_front = base["target_w"] > 0.5
    hidden = base["occluder_w"] > 0.99
    # the occluder hides part of the target: both the target and an occluded part of it are on screen
    assert int(alone_front.sum()) > 100 and int(hidden.sum()) > 100


def test_removal_changes_only_the_footprint_and_shows_the_wall(scene, cameras, target_mask, base):
    res = remove(scene, target_mask)
    assert_untouched(scene, res)
    after, _ = _render(res.scene, cameras, [])
    _check_only_inside(base["colors"], after, base["target_w"] > 0)
    # identical to the scene where the target was never there
    never, _ = _render(make_scene(with_target=False), cameras, [])
    assert torch.allclose(after, never, atol=1e-6)
    # the target's own pixels now show the wall, not the target's red
    seen = base["target_w"] > 0.9
    px = after[seen]
    assert (px - torch.tensor(WALL_RGB)).abs().amax(-1).median() < 0.05
    assert (px - torch.tensor(TARGET_RGB)).abs().amax(-1).min() > 0.3
    _check_occluder_kept(base["colors"], after, base)


def test_recolour_changes_only_the_footprint_and_keeps_occluders(scene, cameras, target_mask, base):
    res = recolour(scene, target_mask, "paint it matte blue")
    after, _ = _render(res.scene, cameras, [])
    _check_only_inside(base["colors"], after, base["target_w"] > 0)
    _check_occluder_kept(base["colors"], after, base)
    seen = base["target_w"] > 0.9
    assert after[seen][:, 2].mean() > after[seen][:, 0].mean() + 0.2  # now blue, not red


def test_replacement_changes_only_the_two_footprints(scene, cameras, target_mask, base):
    ids = scene.attributes["instance_id"]
    from realm.edit import asset_from_mask

    res = replace(scene, target_mask, asset_from_mask(scene, ids == OCCLUDER), keep_proportions=False)
    new_rows = res.source_index < 0
    after, feats = _render(res.scene, cameras, [new_rows])
    _check_only_inside(base["colors"], after, (base["target_w"] > 0) | (feats[..., 0] > 0))
    assert int((feats[..., 0] > 0.5).sum()) > 100  # the asset is visible where the target was
    _check_occluder_kept(base["colors"], after, base)


def test_write_edit_outputs_load_back(scene, cameras, target_mask, tmp_path):
    res = remove(scene, target_mask)
    outs = write_edit(res, tmp_path / "out", original=scene, cameras=cameras, views=2, resolution=48)
    back = read_ply(outs.ply)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(back, name), getattr(res.scene, name)), name
    assert torch.equal(back.attributes["instance_id"].long(), res.scene.attributes["instance_id"].long())
    from PIL import Image

    with Image.open(outs.before_after) as im:
        assert im.size == (2 * 48 + 4, 2 * 36 + 4)
    rec = json.loads(outs.record.read_text())
    assert rec["operation"] == "remove" and rec["target_count"] == int(target_mask.sum())
    assert rec["removed_count"] == int(target_mask.sum()) and rec["outputs"]["ply"] == "edited.ply"
    assert len(rec["inputs"]["scene_tensors_sha256"]) == 64 and "write_ply" in rec["timings_s"]
    assert [p.name for p in (tmp_path / "out").glob(".*")] == [".realm-output.json"]  # no temporary files


def test_cli_edit_end_to_end(scene, cameras, target_mask, tmp_path):
    from realm.cli import main
    from realm.scene import write_ply
    from realm.scene._transforms import write_transforms

    root = tmp_path / "scene"
    write_ply(root / "point_cloud.ply", scene)
    write_transforms(root / "transforms.json", cameras)
    np.save(tmp_path / "mask3d.npy", target_mask.numpy())
    common = ["--mask", str(tmp_path / "mask3d.npy"), "--views", "1", "--resolution", "32"]
    assert (
        main(
            [
                "edit",
                "style",
                str(root),
                *common,
                "--instruction",
                "make it gold",
                "--out",
                str(tmp_path / "s"),
            ]
        )
        == 0
    )
    rec = json.loads((tmp_path / "s" / "edit.json").read_text())
    assert rec["spec"]["finish"] == "metallic" and rec["target"]["kind"] == "mask"
    assert len(rec["inputs"]["scene_ply_sha256"]) == 64
    out = read_ply(tmp_path / "s" / "edited.ply")
    assert torch.equal(out.sh[~target_mask], scene.sh[~target_mask])
    assert (
        main(
            [
                "edit",
                "replace",
                str(root),
                *common,
                "--asset-instance",
                str(OCCLUDER),
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "r" / "edit.json").read_text())["added_count"] == int(
        (scene.attributes["instance_id"] == OCCLUDER).sum()
    )
    assert (
        main(
            [
                "edit",
                "remove",
                str(root),
                *common,
                "--cleanup",
                "--labels",
                "instance_id",
                "--out",
                str(tmp_path / "d"),
            ]
        )
        == 0
    )
    assert len(read_ply(tmp_path / "d" / "edited.ply")) == int((~target_mask).sum())
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), (30, 60, 200), np.uint8)).save(tmp_path / "ref.png")
    style = ["edit", "style", str(root), *common, "--reference", str(tmp_path / "ref.png")]
    assert (
        main(
            [
                *style,
                "--optimize",
                "--opt-cfg.steps",
                "3",
                "--opt-cfg.resolution",
                "24",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    rec = json.loads((tmp_path / "o" / "edit.json").read_text())
    assert rec["parameters"]["mode"] == "optimize" and rec["parameters"]["cfg"]["steps"] == 3
    assert main([*style, "--out", str(tmp_path / "t")]) == 0
    assert json.loads((tmp_path / "t" / "edit.json").read_text())["parameters"]["mode"] == "color_transfer"
    # bad masks are one-line errors, not tracebacks
    np.save(tmp_path / "bad.npy", np.zeros(5, bool))
    assert (
        main(["edit", "remove", str(root), "--mask", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "x")])
        == 1
    )
    assert not (tmp_path / "x" / "edit.json").exists()
    assert main(["edit", "remove", str(root), "--out", str(tmp_path / "x")]) == 1  # no target given
    assert load_mask(tmp_path / "mask3d.npy", len(scene)).sum() == target_mask.sum()


def test_views_covering_prefers_cameras_that_see_the_target(scene, cameras, target_mask):
    from realm.edit._optimize import views_covering
    from realm.scene import Cameras
    from realm.scene._cameras import look_at

    away = Cameras(
        world_to_cam=np.stack([look_at(np.array([0.0, -3.0, 0.5]), np.array([0.0, -6.0, 0.5]))] * 2),
        fx=70.0, fy=70.0, cx=32.0, cy=24.0, width=64, height=48, names=["away_0", "away_1"],
    )  # fmt: skip
    mixed = Cameras.concat([away, cameras[[0]], away, cameras[[2]]])
    got = views_covering(scene, target_mask, mixed, 2, probe_resolution=32)
    assert list(got.names) == [cameras.names[0], cameras.names[2]]
