"""Trained-like scenes: trained-3DGS statistics with exact ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from realm.agent._robust import spatial_core
from realm.sim import SynthConfig, TrainLikeConfig, generate_scene, trainlike_scene


@pytest.fixture(scope="module")
def synth():
    return generate_scene(SynthConfig.preset("small", seed=2, num_train_views=8, num_test_views=1))


def test_trainlike_keeps_ground_truth_consistent(synth):
    src = synth.gaussians
    cfg = TrainLikeConfig(seed=3, sh_noise=0.02)
    tl = trainlike_scene(src, cfg, cameras=synth.train_cameras)
    n, k = src.num_gaussians, cfg.split
    ids = tl.attributes["instance_id"].numpy()
    kids = ids[: n * k].reshape(n, k)
    assert (kids == src.attributes["instance_id"].numpy()[:, None]).all()  # children inherit their id
    # children stay within their surfel's footprint (a few tangent standard deviations)
    off = (tl.means[: n * k].reshape(n, k, 3) - src.means[:, None]).norm(dim=-1)
    assert (off <= 6 * src.scales.max(1).values[:, None]).float().mean() > 0.999
    # floaters: id 0, and in free space (at least the clearance away from every surface Gaussian)
    f = tl.means[n * k :].numpy()
    assert len(f) == round(cfg.floater_share * n) and (ids[n * k :] == 0).all()
    d, _ = cKDTree(src.means.numpy()).query(f)
    assert d.min() >= cfg.floater_clearance
    # trained-like statistics: sizes over orders of magnitude, many semi-transparent Gaussians
    size = tl.scales.max(1).values
    assert size.quantile(0.99) / size.quantile(0.01) > 100
    assert (tl.opacities < 0.6).float().mean() > 0.3
    # seeded: the same config gives the same scene
    again = trainlike_scene(src, cfg, cameras=synth.train_cameras)
    assert torch.equal(again.means, tl.means) and torch.equal(again.sh, tl.sh)


def test_spatial_core_drops_floaters_keeps_the_object(synth):
    tl = trainlike_scene(synth.gaussians, TrainLikeConfig(seed=1), cameras=synth.train_cameras)
    ids = tl.attributes["instance_id"].numpy()
    obj = int(synth.objects[0].id)
    truth = ids == obj
    g = np.random.default_rng(0)
    floaters = np.flatnonzero(ids == 0)
    mask = truth.copy()
    mask[g.choice(floaters, 20, replace=False)] = True  # strays the field labelled like the object
    core = spatial_core(tl.means.numpy(), mask)
    assert not core[ids == 0].any()
    assert core[truth].mean() > 0.98
