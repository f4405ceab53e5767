"""The identity field on a scene with the statistics of a trained 3DGS (``realm.sim.write_trainlike_scene``:
every surfel split, sizes spread over orders of magnitude, semi-transparent Gaussians, needles, huge faint
ones, floaters), built by ``build_field`` with its defaults from SIMULATED masks.

realm's earlier default (association of each view's visible surface samples through a 3D neighbour graph,
then a trained feature field; commit 547a855 and before) reached 0.57 held-out best-match IoU on this scene
and fails this test; the lifting by blend weight passes it (docs/BENCHMARKS.md, "Clean vs trained-like").
"""

from __future__ import annotations

import numpy as np
import pytest

sim = pytest.importorskip("realm.sim")


@pytest.mark.slow
def test_trained_like_room_keeps_its_identity_field(tmp_path):
    from realm.field._build import build_field

    clean, tl = tmp_path / "clean", tmp_path / "trainlike"
    sim.write_scene(
        sim.generate_scene(sim.SynthConfig.preset("small", seed=0)), clean, device="cpu", progress=False
    )
    sim.write_trainlike_scene(clean, tl)
    rep = build_field(tl, "sim:seed=0", tmp_path / "field", device="cpu", progress=False, log=lambda s: None)
    assert rep.quality is not None
    per = rep.quality["best_match_iou_per_instance"]
    iou = rep.quality["best_match_iou_mean"]
    # the die is dropped or joined to the table by the simulated masks in all but four of 48 views, so
    # no lifting finds it; every other instance holds
    assert iou >= 0.8, per
    assert np.median(list(per.values())) >= 0.85, per
    # floaters and huge faint Gaussians are left to no object rather than dragged into one
    labels = rep.field.gaussian_labels().numpy() if rep.field is not None else None
    assert labels is not None and 0.05 < (labels == 0).mean() < 0.5
