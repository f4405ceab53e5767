"""Density-relative association: the same scene at 1x and 3x Gaussians, and floaters in free space."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _scenes import orbit, spheres_scene

from realm.agent import GroundTruthOracle
from realm.field import AssociationConfig, associate
from realm.render._weights import blend_weights
from realm.sim import TrainLikeConfig, simulate_instance_masks, trainlike_scene

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _resample():
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    return importlib.import_module("_bigscene").resample_gaussians


@pytest.fixture(scope="module")
def base():
    scene, gid = spheres_scene()
    scene = scene.replace(attributes={"instance_id": torch.as_tensor(gid, dtype=torch.int64)})
    train = orbit(32, 4.0, 0.0)
    gt = GroundTruthOracle(scene, torch.as_tensor(gid)).id_maps(train)
    masks = [simulate_instance_masks(g, seed=0, view_key=n) for g, n in zip(gt, train.names, strict=True)]
    return scene, train, masks


RELATIVE = AssociationConfig(density_relative=True)


def _assoc(scene, train, masks, cfg=RELATIVE):
    return associate(scene, train, masks, weights=blend_weights(scene, train), cfg=cfg)


def _purity(a, gid):
    """GT instance of each associated object (its Gaussians' majority) and that majority's share."""
    out = {}
    for k, members in a.gaussian_sets.items():
        ids, cnt = np.unique(gid[members], return_counts=True)
        out[k] = (int(ids[cnt.argmax()]), cnt.max() / cnt.sum())
    return out


def test_same_scene_at_1x_and_3x_gives_the_same_ids(base):
    scene, train, masks = base
    dense = _resample()(scene, 3 * scene.num_gaussians, seed=1)
    a1, a3 = _assoc(scene, train, masks), _assoc(dense, train, masks)
    assert a1.num_objects == a3.num_objects == 9
    gid3 = dense.attributes["instance_id"].numpy()
    p3 = _purity(a3, gid3)
    assert sorted(g for g, _ in p3.values()) == list(range(1, 10))
    assert min(s for _, s in p3.values()) > 0.85


def test_floaters_never_open_an_object_nor_join_one(base):
    scene, train, masks = base
    cfg = TrainLikeConfig(
        split=1,
        size_spread=0.0,
        semi_transparent_share=0,
        needle_share=0,
        large_share=0,
        floater_share=0.05,
        floater_clearance=0.3,  # free space at this world's spacing (about 3 cm between surfels)
    )
    tl = trainlike_scene(scene, cfg, cameras=train)
    gid = tl.attributes["instance_id"].numpy()
    floaters = np.flatnonzero(gid == 0)
    assert len(floaters) == round(0.05 * scene.num_gaussians)
    a = _assoc(tl, train, masks)
    assert a.num_objects == 9
    banked = np.concatenate(list(a.gaussian_sets.values()))
    assert not np.isin(floaters, banked).any()


def test_fill_labels_takes_the_neighbours_label_in_that_view_only_when_near():
    from realm.field._association import fill_labels, neighbourhood

    # a line of Gaussians 1 cm apart, one of them (index 5) unlabelled in view 0; a lone one 1 m away
    pts = np.c_[np.r_[np.arange(10) * 0.01, 1.0], np.zeros(11), np.zeros(11)]
    labels = np.zeros((11, 2), np.int32)
    labels[:10, 0] = 3
    labels[5, 0] = 0
    labels[:10, 1] = 0  # view 1 labels nothing: nothing to fill from
    dist, nb = neighbourhood(pts, 4)
    out = fill_labels(labels, dist, nb, AssociationConfig(density_relative=True, graph_k=4, fill_votes=2))
    assert out[5, 0] == 3
    assert out[10, 0] == 0  # the lone Gaussian's neighbours are labelled, but 1 m away
    assert not out[:, 1].any()
    off = fill_labels(labels, dist, nb, AssociationConfig(density_relative=True, graph_k=4, fill_votes=0))
    assert np.array_equal(off, labels)
