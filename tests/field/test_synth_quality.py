"""Identity-field quality on a procedural realm.sim room (the issue's acceptance figure).

8 queryable objects + furniture + room surfaces (16 ground-truth instances), SIMULATED SAM-like masks
(merges, splits, boundary noise, small-region drops, shuffled ids), association through the Gaussians,
training on the CPU, then the rendered id maps of the held-out views against ground truth.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realm.agent import GroundTruthOracle
from realm.field import best_match_iou, labels_field, lift_masks

sim = pytest.importorskip("realm.sim")


def test_field_from_simulated_masks_reaches_085_held_out_best_match_iou():
    cfg = sim.SynthConfig.preset("small", seed=0, num_objects=8, width=240, height=180, num_train_views=64)
    synth = sim.generate_scene(cfg)
    scene, train, test = synth.gaussians, synth.train_cameras, synth.test_cameras
    oracle = GroundTruthOracle(scene, torch.as_tensor(synth.instance_ids))
    gt_train, gt_test = oracle.id_maps(train), oracle.id_maps(test)
    masks = [
        sim.simulate_instance_masks(g, seed=0, view_key=n) for g, n in zip(gt_train, train.names, strict=True)
    ]
    a = lift_masks(scene, train, masks, backend="torch")
    assert a.num_objects >= 14, a.num_objects  # 16 instances; the smallest may never show in a mask
    field = labels_field(a, sharpness=10.0)
    pred = field.render_ids(scene, test, backend="torch").numpy()
    per = best_match_iou(list(pred), list(gt_test))
    assert len(per) >= 14, per
    print(f"held-out best-match IoU: {np.mean(list(per.values())):.3f}", per)
    assert np.mean(list(per.values())) >= 0.85, per
