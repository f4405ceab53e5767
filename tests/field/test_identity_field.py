"""Identity field: lifting simulated masks onto the Gaussians by blend weight, quality, I/O."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _scenes import simulated_views

from realm.errors import SceneFormatError
from realm.field import (
    IdentityField,
    LiftConfig,
    best_match_iou,
    label_purity,
    labels_field,
    lift_masks,
)
from realm.field._lifting import view_evidence
from realm.render._weights import blend_weights


@pytest.fixture(scope="module")
def world():
    scene, gid, train, test, gt_train, gt_test, masks = simulated_views()
    lifting = lift_masks(scene, train, masks, backend="torch")
    return scene, gid, train, test, gt_train, gt_test, masks, lifting


def test_blend_weights_reproduce_the_renderer(world):
    from realm.render import render

    scene, _, train, *_ = world
    feats = torch.randn(scene.num_gaussians, 5, generator=torch.Generator().manual_seed(1))
    w = blend_weights(scene, train[[3]], min_weight=0.0)[0]
    out = render(scene, train[[3]], features=feats, rgb=False, depth="none", backend="torch")
    torch.testing.assert_close(w.render(feats), out.features[0], atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(w.alpha(), out.alpha[0, ..., 0], atol=2e-4, rtol=1e-4)


def test_view_evidence_is_the_blend_weight_inside_each_mask(world):
    """One render and one backward pass give, per Gaussian and mask, the sum of its compositing
    weights over the mask's pixels: the same as summing the sparse weights of the reference rasteriser."""
    scene, _, train, _, _, _, masks, _ = world
    v = 5
    ev = view_evidence(scene, train[[v]], masks[v], backend="torch")
    w = blend_weights(scene, train[[v]], min_weight=0.0)[0]
    lab = torch.as_tensor(masks[v].reshape(-1).astype(np.int64))[w.rows]
    for j, m in enumerate(ev.masks):
        want = torch.zeros(scene.num_gaussians).index_add_(0, w.cols[lab == m], w.vals[lab == m])
        got = torch.as_tensor(ev.mass[:, j].toarray().ravel(), dtype=torch.float32)
        torch.testing.assert_close(got, want, atol=2e-4, rtol=1e-3)
    unmasked = torch.zeros(scene.num_gaussians).index_add_(0, w.cols[lab == 0], w.vals[lab == 0])
    torch.testing.assert_close(torch.as_tensor(ev.unmasked), unmasked, atol=2e-4, rtol=1e-3)


def test_lifting_recovers_every_instance_purely(world):
    _, gid, _, _, _, _, masks, lifting = world
    # the simulated masks shuffle ids per view, so the raw ids are inconsistent across views
    assert not all(np.array_equal(np.unique(masks[0]), np.unique(m)) for m in masks[1:3])
    assert lifting.num_objects == 9
    majority = {}
    for k, members in lifting.gaussian_sets.items():
        ids, counts = np.unique(gid[members], return_counts=True)
        assert counts.max() / counts.sum() > 0.85, (k, dict(zip(ids, counts, strict=True)))
        majority[k] = int(ids[counts.argmax()])
    assert sorted(majority.values()) == list(range(1, 10))  # one object per instance, none twice
    # each view's masks take the object of their Gaussians: the id maps agree with the ground truth
    for gm, m in zip(world[4][:4], lifting.id_maps[:4], strict=True):
        on = m > 0
        agree = np.mean([majority.get(int(a), -1) == int(b) for a, b in zip(m[on], gm[on], strict=True)])
        # measured 0.83 on views 0-3: masks of no object and merged masks are not counted, but a
        # mask whose cluster won the wrong sphere's Gaussians is (a defect of the matching left open)
        assert agree > 0.8, agree


def test_labels_field_matches_ground_truth_on_held_out_views(world, tmp_path):
    scene, gid, train, test, _, gt_test, masks, lifting = world
    field = labels_field(lifting, sharpness=10.0)
    pred = field.render_ids(scene, test, backend="torch").numpy()
    per = best_match_iou(list(pred), list(gt_test))
    assert len(per) == 9
    assert np.mean(list(per.values())) >= 0.85, per
    labels = field.gaussian_labels().numpy()
    assert np.array_equal(labels, lifting.labels)  # unlabelled Gaussians have label 0
    on = labels > 0
    assert label_purity(labels[on], gid[on]) > 0.9
    # save / load round trip
    field.ids = [{"id": k} for k in range(1, field.num_ids + 1)]
    field.save(tmp_path / "f")
    back = IdentityField.load(tmp_path / "f")
    assert torch.equal(back.features, field.features) and torch.equal(back.weight, field.weight)
    assert back.ids == field.ids and back.kind == "labels"


def test_lifting_is_deterministic(world):
    scene, _, train, _, _, _, masks, lifting = world
    again = lift_masks(scene, train, masks, backend="torch")
    assert np.array_equal(again.labels, lifting.labels)
    assert again.mask_assignment == lifting.mask_assignment


def test_associated_masks_keep_their_ids(world):
    """Masks already consistent across views (ground-truth ids) are not matched: each id is an object."""
    scene, gid, train, _, gt_train, *_ = world
    lifting = lift_masks(scene, train, gt_train, backend="torch", associated=True)
    assert lifting.num_objects == 9
    on = lifting.labels > 0
    assert on.mean() > 0.5
    # sphere Gaussians whose footprint lies mostly on ground pixels vote for the ground
    assert label_purity(lifting.labels[on], gid[on]) > 0.93


def test_a_mask_two_objects_were_merged_into_opens_no_object(world):
    """A mask covering two touching spheres in every view (the segmenter merges them everywhere) is one
    object; merged in a few views only, the merge is outvoted and both spheres keep their own id."""
    scene, gid, train, _, gt_train, *_ = world
    merged = [g.copy() for g in gt_train]
    for i in range(0, len(merged), 6):  # every sixth view merges spheres 8 and 9
        merged[i][merged[i] == 9] = 8
    lifting = lift_masks(scene, train, merged, backend="torch")
    owners = {int(np.bincount(lifting.labels[gid == k]).argmax()) for k in (8, 9)}
    assert len(owners) == 2 and 0 not in owners, owners


def test_thresholds_are_checked_by_config():
    cfg = LiftConfig()
    assert 0 < cfg.label_share < 1 and 0 < cfg.link_affinity < 1 and cfg.min_views >= 1


def test_metrics_by_hand():
    p = np.array([[1, 1, 0], [2, 2, 0]])
    g = np.array([[1, 1, 1], [2, 0, 0]])
    per = best_match_iou([p], [g])
    assert per[1] == pytest.approx(2 / 3) and per[2] == pytest.approx(1 / 2)
    assert label_purity(np.array([1, 1, 1, 2]), np.array([5, 5, 6, 6])) == pytest.approx(3 / 4)


def test_loading_bad_fields_fails_clearly(tmp_path):
    with pytest.raises(SceneFormatError, match="not an identity field"):
        IdentityField.load(tmp_path)
    (tmp_path / "field.json").write_text("{broken")
    (tmp_path / "tensors.pt").write_bytes(b"x")
    with pytest.raises(SceneFormatError, match="malformed JSON"):
        IdentityField.load(tmp_path)


def test_field_kinds_load_and_render_their_own_way(tmp_path):
    """A labels field (what ``realm field build`` writes) shows no id where no object holds the pixel; a
    version-1 field without a kind loads as a learned one; an unknown kind is a clear error."""
    import json

    feats = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    f = IdentityField(feats, 10 * torch.eye(2), torch.zeros(2), kind="labels")
    rendered = torch.tensor([[0.9, 0.0], [0.02, 0.0], [0.0, 0.0]])  # object 1, a trace of it, nothing
    ids = f.pixel_ids(rendered, torch.tensor([1.0, 1.0, 1.0]), min_alpha=0.5)
    assert ids.tolist() == [1, 0, 0]  # a learned field would say id 1 everywhere
    learned = IdentityField(feats, 10 * torch.eye(2), torch.zeros(2))
    assert learned.pixel_ids(rendered, torch.ones(3), min_alpha=0.5).tolist() == [1, 1, 1]
    assert f.target_probability(torch.tensor([0, 1]), 1).tolist() == [1.0, 0.5]  # labelled, undecided
    f.save(tmp_path / "f")
    meta = json.loads((tmp_path / "f" / "field.json").read_text())
    assert meta["kind"] == "labels" and meta["version"] == 2
    del meta["kind"]
    meta["version"] = 1
    (tmp_path / "f" / "field.json").write_text(json.dumps(meta))
    assert IdentityField.load(tmp_path / "f").kind == "learned"
    meta["kind"] = "soft"
    (tmp_path / "f" / "field.json").write_text(json.dumps(meta))
    with pytest.raises(SceneFormatError, match="'kind' is 'soft'"):
        IdentityField.load(tmp_path / "f")
