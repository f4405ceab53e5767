"""The identity field's bank loss (``FieldTrainConfig.bank_weight``): the association's per-Gaussian ids
train each Gaussian's own feature, besides the id maps."""

from __future__ import annotations

import numpy as np
import torch
from _scenes import orbit, spheres_scene

from realm.agent import GroundTruthOracle
from realm.field import FieldTrainConfig, train_field
from realm.render._weights import blend_weights


def _world():
    scene, gid = spheres_scene(per_sphere=120, ground=600)
    cams = orbit(4, 4.0, 0.0, width=48, height=36)
    return scene, gid, cams, blend_weights(scene, cams)


def test_bank_loss_teaches_the_ids_the_id_maps_do_not():
    scene, gid, cams, w = _world()
    # the id maps teach the ground (id 1) and leave the spheres' pixels out; the bank gives them id 2
    gt = GroundTruthOracle(scene, torch.as_tensor(gid)).id_maps(cams)
    maps = [(m == 1).astype(np.int32) for m in gt]
    spheres = np.nonzero(gid > 1)[0]
    bank = {1: np.nonzero(gid == 1)[0], 2: spheres}
    kw = dict(steps=60, reg_weight=0.0, reg_every=1, seed=0)

    def labels(cfg: FieldTrainConfig, bank_arg) -> np.ndarray:
        f = train_field(scene, cams, maps, 2, cfg=cfg, progress=False, weights=w, bank=bank_arg)
        return f.gaussian_labels().numpy()

    off = labels(FieldTrainConfig(**kw), bank)
    on = labels(FieldTrainConfig(bank_weight=1.0, **kw), bank)
    assert (off[spheres] == 2).mean() < 0.1  # the id maps alone never teach id 2
    assert (on[spheres] == 2).mean() > 0.95 and (on[gid == 1] == 1).mean() > 0.95
    # no bank given, or weight 0: the same field as without the loss, bit for bit
    assert np.array_equal(labels(FieldTrainConfig(bank_weight=1.0, **kw), None), off)
    f0 = train_field(scene, cams, maps, 2, cfg=FieldTrainConfig(**kw), progress=False, weights=w, bank=bank)
    f1 = train_field(scene, cams, maps, 2, cfg=FieldTrainConfig(**kw), progress=False, weights=w)
    assert torch.equal(f0.features, f1.features)
