"""Local refinement (``realm.agent._refine``): one target, and several targets in one optimisation.

The scene is realm.sim's tiny synthetic world (its exact per-Gaussian instance ids are the truth); the 2D
masks are renders of the true objects, the coarse masks the objects with a share of their Gaussians
removed, so the test checks what refinement is for: putting back what the coarse mask missed.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realm.agent import QueryConfig
from realm.agent._refine import RefineJob, refine_mask, refine_masks
from realm.field import IdentityField
from realm.render import render
from realm.scene import load_scene
from realm.sim import load_ground_truth

CFG = QueryConfig(steps=30, refine_max_side=96)


@pytest.fixture(scope="module")
def world(tiny_synth_world):
    _, scene_dir, field_dir = tiny_synth_world
    scene = load_scene(scene_dir)
    truth = load_ground_truth(scene_dir)
    field = IdentityField.load(field_dir)
    ids = np.asarray(truth.gaussian_ids)
    objects = [i.id for i in truth.objects]
    # the two objects with the most Gaussians
    big = sorted(objects, key=lambda i: -int((ids == i).sum()))[:2]
    return scene, field, ids, big


def _job(scene, ids: np.ndarray, obj: int, seed: int) -> tuple[RefineJob, np.ndarray]:
    """A refinement of ``obj`` from the 6 training views that see most of it, with a coarse mask that
    lost 40 % of its Gaussians (seeded), and the true 3D mask."""
    true = ids == obj
    rng = np.random.default_rng(seed)
    coarse = true & (rng.random(len(true)) > 0.4)
    feats = torch.as_tensor(np.stack([true, coarse], 1).astype(np.float32))
    out = render(scene.gaussians, scene.cameras, features=feats, rgb=False, backend="torch")
    assert out.features is not None
    maps = out.features.numpy() > 0.5  # (C, H, W, 2)
    best = np.argsort(-maps[..., 0].sum((1, 2)))[:6]
    job = RefineJob(
        coarse,
        scene.cameras[best.tolist()],
        [maps[i, ..., 0] for i in best],
        [maps[i, ..., 1] for i in best],
        target_id=None,
    )
    return job, true


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(1.0, float((a | b).sum()))


def test_refinement_puts_back_what_the_coarse_mask_missed(world):
    scene, field, ids, big = world
    job, true = _job(scene, ids, big[0], seed=0)
    refined = refine_mask(
        scene.gaussians, field, job.coarse, job.cams, job.masks, job.regions, cfg=CFG, backend="torch"
    )
    assert refined.shape == true.shape and refined.dtype == bool
    assert _iou(refined, true) > _iou(job.coarse, true) + 0.1
    # what it adds is mostly the object's own Gaussians (its missing 40 %)
    added = refined & ~job.coarse
    assert (added & true).sum() > 3 * (added & ~true).sum()


def test_several_targets_in_one_optimisation_give_each_its_own_result(world):
    scene, field, ids, big = world
    jobs = [_job(scene, ids, obj, seed=k)[0] for k, obj in enumerate(big)]
    timings: dict[str, float] = {}
    together = refine_masks(scene.gaussians, field, jobs, cfg=CFG, backend="torch", timings=timings)
    alone = [
        refine_mask(scene.gaussians, field, j.coarse, j.cams, j.masks, j.regions, cfg=CFG, backend="torch")
        for j in jobs
    ]
    assert len(together) == 2 and "refine_steps_only" in timings
    for t, a, j in zip(together, alone, jobs, strict=True):
        np.testing.assert_array_equal(t, a)
        assert (t != j.coarse).any()  # each target's refinement did something
    # a job with nothing to refine keeps its coarse mask, and does not disturb the others
    empty = RefineJob(
        jobs[0].coarse,
        jobs[0].cams,
        [np.zeros_like(m) for m in jobs[0].masks],
        [np.zeros_like(m) for m in jobs[0].masks],
    )
    mixed = refine_masks(scene.gaussians, field, [empty, jobs[1]], cfg=CFG, backend="torch")
    np.testing.assert_array_equal(mixed[0], jobs[0].coarse)
    np.testing.assert_array_equal(mixed[1], alone[1])


def test_only_the_unfrozen_gaussians_are_optimised_and_the_result_is_the_same(world, monkeypatch):
    """The frozen Gaussians' share of each pixel is rendered once and only the others' values are
    optimised (``FrozenRaster.columns``); rendering every candidate at each step with the frozen ones
    at their coarse values (the path gsplat's raster mode takes) gives the same refined mask."""
    from realm.agent import _refine
    from realm.render._frozen import FrozenRaster

    scene, field, ids, big = world
    job, _ = _job(scene, ids, big[0], seed=2)
    prob = _refine._setup(scene.gaussians, field, job, cfg=CFG, backend="torch")
    assert prob is not None and prob.scatter is None
    n_moved = prob.fr.num_gaussians
    fast = refine_masks(scene.gaussians, field, [job], cfg=CFG, backend="torch")[0]
    monkeypatch.setattr(FrozenRaster, "columns", lambda self, keep: None)
    full = _refine._setup(scene.gaussians, field, job, cfg=CFG, backend="torch")
    assert full is not None and full.scatter is not None
    assert full.fr.num_gaussians > n_moved > 0  # some candidates are frozen, and the fast path drops them
    slow = refine_masks(scene.gaussians, field, [job], cfg=CFG, backend="torch")[0]
    np.testing.assert_array_equal(fast, slow)
    assert (fast != job.coarse).any()


def test_a_field_sure_of_every_candidate_refines_nothing_and_renders_nothing(world, monkeypatch):
    """With ``refine_confidence`` every Gaussian the field is sure about keeps its coarse value; when that
    is every candidate, the coarse mask is the result and no blend weights are computed."""
    import dataclasses

    from realm.render._frozen import FrozenRaster

    scene, field, ids, big = world
    job, _ = _job(scene, ids, big[0], seed=0)
    feats = field.features.clone()
    feats[feats.abs().sum(1) == 0, 0] = 1.0  # every Gaussian labelled: the field is sure of each
    sure = dataclasses.replace(field, features=feats)
    job = dataclasses.replace(job, target_id=1)
    cfg = dataclasses.replace(CFG, refine_confidence=0.9)
    unsure = refine_masks(scene.gaussians, field, [job], cfg=dataclasses.replace(cfg, refine_confidence=1.0))
    assert (unsure[0] != job.coarse).any()  # the same job refines something when nothing is frozen

    def no_weights(*args, **kwargs):
        raise AssertionError("blend weights computed for a job with nothing to refine")

    monkeypatch.setattr(FrozenRaster, "build", no_weights)
    out = refine_masks(scene.gaussians, sure, [job], cfg=cfg, backend="torch")
    np.testing.assert_array_equal(out[0], job.coarse)
