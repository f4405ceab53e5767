"""The agent's renders kept per field (:class:`realm.agent._view_cache.ViewCache`,
:meth:`QueryEngine.prepare`): a view is rendered once, and a prepared engine's query renders only its
close-ups, with the same result as an engine that renders everything."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "field"))
from _scenes import orbit, spheres_scene  # noqa: E402

from realm.agent import GroundTruthOracle, QueryConfig, QueryEngine  # noqa: E402
from realm.agent._view_cache import ViewCache  # noqa: E402
from realm.field import IdentityField  # noqa: E402
from realm.sim import make_simulated_grounder, make_simulated_segmenter  # noqa: E402
from realm.sim._gt import one_hot  # noqa: E402

CFG = QueryConfig(render_max_side=128, n_cluster=8, n_global=4, steps=5, prepare_next=False)


@pytest.fixture(scope="module")
def world():
    scene, gid = spheres_scene(per_sphere=300, ground=1500)
    ids = torch.as_tensor(gid)
    k = int(ids.max())
    field = IdentityField(one_hot(ids, k), 8.0 * torch.eye(k), torch.zeros(k))
    train = orbit(16, 4.0, 0.0, width=96, height=72)
    oracle = GroundTruthOracle(scene, ids, backend="torch")
    instances = [{"id": 1, "name": "ground", "category": "floor", "kind": "room", "color": [0.5] * 3}]
    instances += [
        {"id": j + 2, "name": f"ball_{j}", "category": "ball", "kind": "object", "color": [0.2] * 3}
        for j in range(8)
    ]
    return scene, field, train, oracle, instances


def _engine(world) -> QueryEngine:
    scene, field, train, oracle, _ = world
    return QueryEngine(scene, field, train, cfg=CFG, backend="torch", ground_truth=oracle)


def test_cache_keys_are_exact_and_the_least_recently_used_views_go_first():
    cams = orbit(3, 4.0, 0.0, width=8, height=6)
    imgs = [np.full((6, 8, 3), i, np.uint8) for i in range(3)]
    ids = [np.full((6, 8), i, np.int32) for i in range(3)]
    per_view = imgs[0].nbytes + ids[0].nbytes
    cache = ViewCache(max_bytes=2 * per_view)
    cache.store(cams, 0.5, imgs, ids)
    assert len(cache) == 2 and cache.nbytes == 2 * per_view  # the first view went
    hits = cache.lookup(cams, 0.5)
    assert hits[0] is None and hits[1] is not None and hits[1][0] is imgs[1] and hits[2][1] is ids[2]
    assert cache.lookup(cams, 0.4) == [None] * 3  # another id-map cut is another render
    cache.lookup(cams[[1]], 0.5)  # view 1 used again: view 2 is now the least recently used
    cache.store(cams[[0]], 0.5, imgs[:1], ids[:1])
    assert [h is not None for h in cache.lookup(cams, 0.5)] == [True, True, False]
    nudged = cams[[2]]
    nudged.world_to_cam = nudged.world_to_cam.copy()
    nudged.world_to_cam[0, 0, 3] += 1e-9
    assert cache.lookup(nudged, 0.5) == [None]


def test_a_view_is_rendered_once(world, monkeypatch):
    eng = _engine(world)
    cams = world[2][[0, 3, 5]]
    first = eng.render_views(cams, [0, 3, 5])
    calls = []
    monkeypatch.setattr(eng, "_render_uncached", lambda c, cfg: calls.append(len(c)))
    again = eng.render_views(cams[[2, 0]], [5, 0])
    assert calls == []
    assert again.images[0] is first.images[2] and again.id_maps[1] is first.id_maps[0]
    # the cached arrays are the renders themselves: a fresh engine draws the same pixels
    fresh = _engine(world).render_views(cams, [0, 3, 5])
    for a, b in zip(first.images + first.id_maps, fresh.images + fresh.id_maps, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_prepared_engine_renders_only_close_ups_and_answers_the_same(world):
    scene, field, train, oracle, instances = world
    prompts = {f"ball_{j}": {"explicit": [f"the ball number {j}"]} for j in range(8)}
    grounder = make_simulated_grounder("sim:p=0,malformed_rate=0", instances=instances, prompts=prompts)
    segmenter = make_simulated_segmenter("sim")
    plain, prepared = _engine(world), _engine(world)
    cand = prepared.prepare()
    n_prepared = len(prepared.views)
    assert n_prepared == 2 * len(cand.images)  # the candidates at the camera resolution and at local scale
    for j in (0, 6):  # a ball alone and one of the touching pair
        text = f"the ball number {j}"
        miss0 = prepared.views.misses
        a = prepared.run(text, grounder, segmenter)
        b = plain.run(text, grounder, segmenter)
        assert a.found and a.target_id == b.target_id
        np.testing.assert_array_equal(a.mask3d, b.mask3d)
        np.testing.assert_array_equal(a.coarse_mask3d, b.coarse_mask3d)
        assert a.local_views == b.local_views and len(a.local_answers) > 0
        # what the prepared engine rendered for the query: close-ups only (no training view)
        closeups = sum(
            ans.view.startswith(("closeup", "verify")) for ans in a.local_answers + a.verify_answers
        )
        assert prepared.views.misses - miss0 == closeups > 0


def test_with_the_close_ups_prepared_a_query_renders_nothing(world):
    scene, field, train, oracle, instances = world
    prompts = {f"ball_{j}": {"explicit": [f"the ball number {j}"]} for j in range(8)}
    grounder = make_simulated_grounder("sim:p=0,malformed_rate=0", instances=instances, prompts=prompts)
    eng, plain = _engine(world), _engine(world)
    cand = eng.prepare(closeups=True)
    n_ids = len([t for t in torch.unique(eng.labels).tolist() if t > 0])
    assert len(eng.views) == 2 * len(cand.images) + CFG.n_closeups * n_ids
    miss0 = eng.views.misses
    a = eng.run("the ball number 3", grounder, make_simulated_segmenter("sim"))
    b = plain.run("the ball number 3", grounder, make_simulated_segmenter("sim"))
    assert eng.views.misses == miss0 and a.found
    np.testing.assert_array_equal(a.mask3d, b.mask3d)
