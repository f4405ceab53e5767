"""LMSeg on a procedural realm.sim scene: at p = 0 it names the target in every view that shows it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realm.agent import GroundTruthOracle, lmseg
from realm.render import render

sim = pytest.importorskip("realm.sim")


def test_lmseg_at_p0_names_every_object_in_every_view_that_shows_it():
    synth = sim.generate_scene(sim.SynthConfig.preset("small", seed=0))
    scene = synth.gaussians
    cams = synth.train_cameras[list(range(len(synth.train_cameras)))]
    oracle = GroundTruthOracle(scene, torch.as_tensor(synth.instance_ids))
    gts = oracle.id_maps(cams)
    with torch.no_grad():
        imgs = (render(scene, cams, depth="none").colors.clamp(0, 1) * 255).to(torch.uint8).numpy()
    rows = [i.to_json() for i in synth.instances]
    # p = 0 and no malformed replies: a grounder that never errs (it still jitters every box)
    grounder = sim.make_simulated_grounder("sim:p=0,malformed_rate=0", instances=rows, prompts=synth.prompts)
    seg = sim.make_simulated_segmenter("sim")
    thr = grounder.cfg.min_visible_px  # the grounder's own "visible" threshold (pixels)
    checked, wrong = 0, []
    for obj in synth.objects:
        for kind in ("explicit", "implicit"):
            query = synth.prompts[obj.name][kind][0]
            for v in range(len(cams)):
                if (gts[v] == obj.id).sum() < max(thr, grounder.cfg.min_visible_share * gts[v].size):
                    continue
                view = sim.SimView(key=f"{cams.names[v]}", gt_ids=gts[v])
                r = lmseg(cams.names[v], imgs[v], gts[v], query, grounder, seg, context=view)
                checked += 1
                if r.target_id != obj.id:
                    wrong.append((obj.name, kind, cams.names[v], r.target_id, int((gts[v] == obj.id).sum())))
    assert checked > 300, checked
    assert not wrong, wrong[:10]


def test_a_mask_leaking_into_a_neighbour_still_names_the_boxed_object():
    from realm.agent import id_under_mask

    ids = np.zeros((40, 60), np.int32)
    ids[10:20, 10:20] = 3  # the boxed object (100 px)
    ids[10:20, 20:45] = 2  # its neighbour
    mask = np.zeros_like(ids, bool)
    mask[10:20, 10:32] = True  # the object + 120 px leaked into the neighbour
    assert id_under_mask(mask, ids) == (2, 120 / 220)  # by area alone: the neighbour
    assert id_under_mask(mask, ids, (10, 10, 20, 20)) == (3, 100 / 220)  # the box decides
    assert id_under_mask(mask, ids, (12, 11, 44, 19))[0] == 2  # a box drawn around the neighbour
    assert id_under_mask(np.zeros_like(mask), ids, (0, 0, 5, 5)) == (None, 0.0)
