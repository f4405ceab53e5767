"""Edits of a procedural synthetic scene (realm.sim) judged with its ground-truth instance ids."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _edit_scene import assert_untouched

from realm.edit import asset_from_mask, instance_mask, oriented_box, remove, replace

sim = pytest.importorskip("realm.sim")


@pytest.fixture(scope="module")
def synth():
    return sim.generate_scene(sim.SynthConfig.preset("small", seed=0))


def test_removing_an_object_changes_only_its_footprint(synth):
    from realm.edit._optimize import views_covering
    from realm.render import render

    scene = synth.gaussians
    obj = max(synth.objects, key=lambda i: i.num_gaussians)
    mask = instance_mask(scene, obj.id)
    cams = views_covering(scene, mask, synth.cameras, 2, probe_resolution=40).resized_to(80, 60)
    res = remove(scene, mask)
    assert_untouched(scene, res)
    with torch.no_grad():
        before = render(scene, cams, features=mask.float()[:, None], depth="none")
        after = render(res.scene, cams, depth="none").colors
    foot = before.features[..., 0] > 0
    assert int((before.features[..., 0] > 0.5).sum()) > 20  # the object is on screen
    changed = (after - before.colors).abs().amax(-1) > 1e-5
    grown = torch.nn.functional.max_pool2d(foot.float()[:, None], 5, stride=1, padding=2)[:, 0] > 0
    assert bool(changed.any()) and int((changed & ~grown).sum()) == 0


def test_replacing_an_object_centres_the_asset_on_it(synth):
    scene = synth.gaussians
    objs = sorted(synth.objects, key=lambda i: i.num_gaussians)
    target, source = objs[-1], objs[-2]
    mask = instance_mask(scene, target.id)
    res = replace(
        scene, mask, asset_from_mask(scene, instance_mask(scene, source.id)), keep_proportions=False
    )
    assert_untouched(scene, res)
    up = np.array([0.0, 0.0, 1.0])
    tb = oriented_box(scene.means[mask].double().numpy(), up)
    nb = oriented_box(res.scene.means[res.source_index < 0].double().numpy(), up)
    assert np.linalg.norm(nb.center - tb.center) < 0.05 * tb.diagonal
    assert bool((res.scene.attributes["instance_id"][res.source_index < 0] == target.id).all())
