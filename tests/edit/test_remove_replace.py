"""Removal and replacement on the hand-made scene: invariants and geometry (no rendering)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _edit_scene import OCCLUDER, TARGET, assert_untouched, make_scene

from realm.edit import CleanupConfig, asset_from_mask, oriented_box, remove, replace, stray_mask
from realm.edit._geometry import quat_to_matrix
from realm.errors import ConfigError
from realm.render._sh import eval_sh
from realm.scene import GaussianScene


def test_remove_deletes_exactly_the_target(scene, target_mask):
    res = remove(scene, target_mask)
    assert len(res.scene) == len(scene) - int(target_mask.sum())
    assert torch.equal(res.source_index, torch.nonzero(~target_mask).squeeze(1))
    assert not bool((res.scene.attributes["instance_id"] == TARGET).any())
    assert_untouched(scene, res)
    never = make_scene(with_target=False)  # the scene where the target was never there
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(res.scene, name), getattr(never, name))
    rec = res.record
    assert rec["operation"] == "remove" and rec["target_count"] == int(target_mask.sum())
    assert rec["removed_count"] == rec["target_count"] and rec["added_count"] == 0


def _with_strays(scene: GaussianScene, target_mask: torch.Tensor) -> tuple[GaussianScene, torch.Tensor]:
    """Append faint tiny floaters inside the target and a few opaque big ones far away."""
    rng = np.random.default_rng(7)
    tm = scene.means[target_mask]
    lo, hi = tm.min(0).values.numpy(), tm.max(0).values.numpy()
    centre = (lo + hi) / 2
    inside = centre + rng.uniform(-0.3, 0.3, size=(40, 3)) * (hi - lo)
    far = centre + np.array([0.0, 0.0, 3.0]) + rng.normal(0, 0.05, size=(10, 3))
    m = np.concatenate([inside, far])
    n = len(m)
    strays = GaussianScene(
        means=torch.tensor(m, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), math.log(0.003)),
        opacity_logits=torch.cat([torch.full((40,), -3.0), torch.full((10,), -3.0)]),
        sh=torch.zeros(n, scene.sh.shape[1], 3),
        attributes={"instance_id": torch.full((n,), -1, dtype=torch.int32)},
    )
    both = GaussianScene.concat([scene, strays])
    stray_truth = torch.cat([torch.zeros(len(scene), dtype=torch.bool), torch.arange(n) < 40])
    return both, stray_truth


def test_cleanup_removes_floaters_inside_the_hull_only(scene, target_mask):
    both, truth = _with_strays(scene, target_mask)
    mask = torch.cat([target_mask, torch.zeros(len(both) - len(scene), dtype=torch.bool)])
    got = stray_mask(both, mask)
    assert torch.equal(got, truth)  # the 40 floaters inside; not the far ones, not the opaque occluder
    # with labels: the occluder/wall (other instances) are protected even when large and opaque
    labels = both.attributes["instance_id"]
    got_l = stray_mask(both, mask, labels=labels, cfg=CleanupConfig(hull_dilation=0.5))
    assert bool(got_l[truth].all())
    assert not bool(got_l[(labels == OCCLUDER) | (labels == 0)].any())
    res = remove(both, mask, cleanup=True)
    assert res.record["removed_strays"] == 40
    assert_untouched(both, res)


def test_remove_rejects_bad_masks(scene):
    with pytest.raises(ConfigError, match="no Gaussian"):
        remove(scene, torch.zeros(len(scene), dtype=torch.bool))
    with pytest.raises(ConfigError, match="shape"):
        remove(scene, torch.ones(3, dtype=torch.bool))


def _asset(seed: int = 3, n: int = 500) -> GaussianScene:
    """A yellow box 0.2 x 0.6 x 0.4 (long along y) somewhere else, rotated 40 degrees about z."""
    rng = np.random.default_rng(seed)
    local = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.array([0.2, 0.6, 0.4])
    a = math.radians(40)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    means = local @ rz.T + np.array([5.0, -2.0, 3.0])
    sh = np.zeros((n, 4, 3))
    sh[:, 0] = (np.array([0.9, 0.8, 0.1]) - 0.5) / 0.28209479177387814
    sh[:, 1:] = rng.normal(0, 0.1, size=(n, 3, 3))
    return GaussianScene(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(rng.normal(size=(n, 4)), dtype=torch.float32),
        log_scales=torch.full((n, 3), math.log(0.03)),
        opacity_logits=torch.full((n,), 3.0),
        sh=torch.tensor(sh, dtype=torch.float32),
    )


@pytest.mark.parametrize("keep_proportions", [False, True])
def test_replace_fits_the_asset_to_the_target_box(scene, target_mask, keep_proportions):
    asset = _asset()
    res = replace(scene, target_mask, asset, keep_proportions=keep_proportions)
    assert_untouched(scene, res)
    n_keep = int((~target_mask).sum())
    assert len(res.scene) == n_keep + len(asset)
    assert bool((res.source_index[n_keep:] == -1).all()) and bool(res.modified[n_keep:].all())
    new = res.scene.subset(torch.arange(n_keep, len(res.scene)))
    up = np.array([0.0, 0.0, 1.0])
    tb = oriented_box(scene.means[target_mask].double().numpy(), up, percentile=2.0)
    nb = oriented_box(new.means.double().numpy(), up, percentile=2.0)
    size = tb.diagonal
    # bottom centres coincide; with per-axis fit the whole box (centre, extents) matches
    assert np.linalg.norm(nb.bottom_center - tb.bottom_center) < 0.03 * size
    if keep_proportions:
        ratios = tb.extents / np.array([0.6, 0.2, 0.4])  # asset's (major, minor, up) extents
        s = ratios.min()
        assert np.allclose(np.sort(nb.extents), np.sort(s * np.array([0.6, 0.2, 0.4])), rtol=0.06)
        assert np.linalg.norm((nb.center - tb.center)[:2]) < 0.03 * size
    else:
        assert np.linalg.norm(nb.center - tb.center) < 0.03 * size
        assert np.allclose(nb.extents, tb.extents, rtol=0.06)
    # the instance id of the new Gaussians is the target's; the scene keeps its SH degree
    assert (
        bool((new.attributes["instance_id"] == TARGET).all()) and res.scene.sh.shape[1] == scene.sh.shape[1]
    )
    assert res.record["added_count"] == len(asset) and res.record["removed_count"] == int(target_mask.sum())


def test_replace_rotates_view_dependent_colour_with_the_asset(scene, target_mask):
    asset = _asset()
    res = replace(scene, target_mask, asset, keep_proportions=True)
    rot = torch.tensor(res.record["fit"]["rotation"], dtype=torch.float64)
    n_keep = int((~target_mask).sum())
    new = res.scene.subset(torch.arange(n_keep, len(res.scene)))
    d = torch.nn.functional.normalize(torch.randn(len(asset), 3, dtype=torch.float64), dim=-1)
    # the moved asset shows towards d what the original showed towards R^T d
    got = eval_sh(1, d, new.sh.double())
    want = eval_sh(1, d @ rot, asset.sh.double())
    assert torch.allclose(got, want, atol=1e-4)
    # Gaussian orientations rotate with it
    r_new = quat_to_matrix(new.quats.double())
    r_old = quat_to_matrix(asset.quats.double())
    assert torch.allclose(r_new, rot @ r_old, atol=1e-5)
    dc_only = replace(scene, target_mask, asset, sh_mode="dc_only").scene.sh[n_keep:]
    assert bool((dc_only[:, 1:] == 0).all()) and torch.equal(dc_only[:, 0], asset.sh[:, 0])


def test_replace_with_another_instance_of_the_scene(scene, target_mask):
    occ = scene.attributes["instance_id"] == OCCLUDER
    res = replace(scene, target_mask, asset_from_mask(scene, occ), keep_proportions=False)
    assert_untouched(scene, res)
    n_keep = int((~target_mask).sum())
    # the original occluder is still there, unchanged, and a stretched copy stands at the target
    assert int((res.scene.attributes["instance_id"][:n_keep] == OCCLUDER).sum()) == int(occ.sum())
    assert bool((res.scene.attributes["instance_id"][n_keep:] == TARGET).all())  # it takes the target's id
    new_centre = res.scene.means[n_keep:].mean(0)
    assert torch.linalg.norm(new_centre - scene.means[target_mask].mean(0)) < 0.05
    with pytest.raises(ConfigError):
        replace(scene, target_mask, asset_from_mask(scene, occ), no_such_option=1)


def test_replace_with_a_ply_asset_rotates_its_normals(scene, target_mask, tmp_path):
    from realm.edit import load_asset
    from realm.scene import write_ply

    asset = _asset()
    normals = torch.nn.functional.normalize(torch.randn(len(asset), 3), dim=1)
    normals[:5] = 0
    asset.attributes["normals"] = normals
    write_ply(tmp_path / "asset.ply", asset)
    loaded = load_asset(tmp_path / "asset.ply")
    assert torch.equal(loaded.means, asset.means) and torch.equal(loaded.sh, asset.sh)
    res = replace(scene, target_mask, loaded)
    assert_untouched(scene, res)
    moved = replace(
        scene.replace(attributes={**scene.attributes, "normals": torch.zeros(len(scene), 3)}),
        target_mask,
        loaded,
    )
    n_keep = int((~target_mask).sum())
    rot = torch.tensor(moved.record["fit"]["rotation"], dtype=torch.float32)
    got = moved.scene.attributes["normals"][n_keep:]
    assert torch.allclose(got[5:], normals[5:] @ rot.T, atol=1e-5) and bool((got[:5] == 0).all())
