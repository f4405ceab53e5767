"""Identity field: association of simulated masks through the Gaussians, training, quality, I/O."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _scenes import orbit, spheres_scene

from realm.agent import GroundTruthOracle
from realm.errors import SceneFormatError
from realm.field import (
    AssociationConfig,
    FieldTrainConfig,
    IdentityField,
    associate,
    best_match_iou,
    compact_ids,
    label_purity,
    train_field,
)
from realm.field._association import surface_from_render, surface_from_weights
from realm.render._weights import blend_weights
from realm.sim import simulate_instance_masks


@pytest.fixture(scope="module")
def world():
    scene, gid = spheres_scene()
    train, test = orbit(32, 4.0, 0.0), orbit(5, 3.5, 0.3, prefix="t")
    oracle = GroundTruthOracle(scene, torch.as_tensor(gid))
    gt_train, gt_test = oracle.id_maps(train), oracle.id_maps(test)
    masks = [
        simulate_instance_masks(g, seed=0, view_key=n) for g, n in zip(gt_train, train.names, strict=True)
    ]
    weights = blend_weights(scene, train)
    return scene, gid, train, test, gt_train, gt_test, masks, weights


def test_blend_weights_reproduce_the_renderer(world):
    from realm.render import render

    scene, _, train, *_ = world
    feats = torch.randn(scene.num_gaussians, 5, generator=torch.Generator().manual_seed(1))
    w = blend_weights(scene, train[[3]], min_weight=0.0)[0]
    out = render(scene, train[[3]], features=feats, rgb=False, depth="none", backend="torch")
    torch.testing.assert_close(w.render(feats), out.features[0], atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(w.alpha(), out.alpha[0, ..., 0], atol=2e-4, rtol=1e-4)


def test_association_recovers_every_instance_purely(world):
    scene, gid, train, _, _, _, masks, weights = world
    # the simulated masks shuffle ids per view, so the raw ids are inconsistent across views
    assert not all(np.array_equal(np.unique(masks[0]), np.unique(m)) for m in masks[1:3])
    a = associate(scene, train, masks, weights=weights)
    assert a.num_objects == 9
    majority = {}
    for k, members in a.gaussian_sets.items():
        ids, counts = np.unique(gid[members], return_counts=True)
        assert counts.max() / counts.sum() > 0.85, (k, dict(zip(ids, counts, strict=True)))
        majority[k] = int(ids[counts.argmax()])
    assert sorted(majority.values()) == list(range(1, 10))  # one object per instance, none twice


def test_render_gradient_surfaces_equal_sparse_weight_surfaces(world):
    """The GPU path (per-mask weight masses from one backward pass) labels the same Gaussians."""
    scene, _, train, _, _, _, masks, weights = world
    for v in (0, 7):
        a = surface_from_weights(weights[v], masks[v])
        b = surface_from_render(scene, train[[v]], masks[v], backend="torch")
        assert len(a.gaussians) > 500
        ia, ib = dict(zip(a.gaussians, a.labels, strict=True)), dict(zip(b.gaussians, b.labels, strict=True))
        same = sum(ib.get(g) == lab for g, lab in ia.items())
        # weights below the sparse extraction's floor make the rare borderline difference
        assert same >= 0.995 * max(len(ia), len(ib)), (same, len(ia), len(ib))


def test_association_without_precomputed_weights_matches(world):
    scene, gid, train, _, _, _, masks, weights = world

    def purity(a):
        return label_purity(
            np.concatenate([np.full(len(m), k) for k, m in a.gaussian_sets.items()]),
            np.concatenate([gid[m] for m in a.gaussian_sets.values()]),
        )

    a = associate(scene, train, masks, backend="torch")
    b = associate(scene, train, masks, weights=weights)
    assert a.num_objects == b.num_objects == 9
    assert abs(purity(a) - purity(b)) < 0.01, (purity(a), purity(b))


def test_association_with_depth_surfaces_also_separates_objects(world):
    scene, gid, train, _, _, _, masks, _ = world
    a = associate(scene, train, masks, cfg=AssociationConfig(surface="depth"), backend="torch")
    purity = label_purity(
        np.concatenate([np.full(len(m), k) for k, m in a.gaussian_sets.items()]),
        np.concatenate([gid[m] for m in a.gaussian_sets.values()]),
    )
    assert a.num_objects >= 8 and purity > 0.9


def test_trained_field_matches_ground_truth_on_held_out_views(world, tmp_path):
    scene, gid, train, test, _, gt_test, masks, weights = world
    a = associate(scene, train, masks, weights=weights)
    field = train_field(
        scene,
        train,
        a.id_maps,
        a.num_objects,
        cfg=FieldTrainConfig(steps=400),
        progress=False,
        weights=weights,
    )
    pred = field.render_ids(scene, test, backend="torch").numpy()
    per = best_match_iou(list(pred), list(gt_test))
    assert len(per) == 9
    assert np.mean(list(per.values())) >= 0.85, per
    assert label_purity(field.gaussian_labels().numpy(), gid) > 0.8
    # save / load round trip
    field.ids = [{"id": k} for k in range(1, field.num_ids + 1)]
    field.save(tmp_path / "f")
    back = IdentityField.load(tmp_path / "f")
    assert torch.equal(back.features, field.features) and torch.equal(back.weight, field.weight)
    assert back.ids == field.ids


def test_training_is_deterministic_and_resumable(world, tmp_path):
    scene, _, train, _, _, _, masks, weights = world
    ids, k, _ = compact_ids(masks[:6])
    cfg = FieldTrainConfig(steps=20, checkpoint_every=10, seed=3)
    a = train_field(scene, train[list(range(6))], ids, k, cfg=cfg, progress=False, weights=weights[:6])
    b = train_field(scene, train[list(range(6))], ids, k, cfg=cfg, progress=False, weights=weights[:6])
    assert torch.equal(a.features, b.features)
    ck = tmp_path / "ck.pt"
    train_field(
        scene,
        train[list(range(6))],
        ids,
        k,
        cfg=FieldTrainConfig(steps=10, checkpoint_every=10, seed=3),
        progress=False,
        weights=weights[:6],
        checkpoint=ck,
    )
    c = train_field(
        scene,
        train[list(range(6))],
        ids,
        k,
        cfg=cfg,
        progress=False,
        weights=weights[:6],
        checkpoint=ck,
        resume=True,
    )
    assert c.provenance["resumed_from"] == 10
    torch.testing.assert_close(c.features, a.features)


def test_training_is_bitwise_reproducible_on_several_threads(world):
    """Two trainings with the same seed give the same field when torch uses two CPU threads (the
    neighbour regulariser's gather must not accumulate its gradient in a thread-dependent order)."""
    scene, _, train, _, _, _, masks, weights = world
    ids, k, _ = compact_ids(masks[:4])
    cfg = FieldTrainConfig(steps=12, seed=5, reg_every=1, reg_samples=8192)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = [
            train_field(scene, train[[0, 1, 2, 3]], ids, k, cfg=cfg, progress=False, weights=weights[:4])
            for _ in range(3)
        ]
    finally:
        torch.set_num_threads(threads)
    for r in runs[1:]:
        assert torch.equal(r.features, runs[0].features)
        assert torch.equal(r.weight, runs[0].weight)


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
