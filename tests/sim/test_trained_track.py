"""The trained track on the CPU: a synthetic scene's images trained into a 3DGS, its ground truth beside it,
then identity field, one query and its score, through the ordinary scene path.

The 2D models are SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading ground truth.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from realm.agent import Agent, GroundTruthOracle
from realm.field._build import build_field
from realm.scene import load_scene, read_ply
from realm.sim import (
    SynthConfig,
    generate_scene,
    read_ground_truth,
    trained_track_config,
    write_scene,
    write_trained_track,
)


@pytest.fixture(scope="module")
def track(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("track")
    cfg = SynthConfig.preset(
        "small",
        seed=0,
        num_objects=3,
        width=64,
        height=48,
        num_train_views=10,
        num_test_views=2,
        gaussians_per_object=300,
        num_points3d=800,
    )
    src = root / "surfel"
    write_scene(generate_scene(cfg), src, device="cpu", render_backend="torch", progress=False)
    out = root / "trained"
    write_trained_track(src, out, trained_track_config(80, seed=0, cap_max=2_500), device="cpu")
    return src, out


def test_trained_scene_keeps_the_source_ground_truth(track) -> None:
    src, out = track
    scene = load_scene(out)
    source = load_scene(src)
    assert scene.gaussians is not None and scene.format == "inria-output"
    # a different set of Gaussians: trained, not the surfels
    assert scene.gaussians.num_gaussians != source.gaussians.num_gaussians
    # same cameras (names, sizes), same test masks, the source surfels in gt_source/
    assert [Path(n).stem for n in scene.cameras.names] == [Path(n).stem for n in source.cameras.names]
    assert np.array_equal(scene.cameras.width, source.cameras.width)
    masks = sorted(f.relative_to(src) for f in (src / "test_mask").rglob("*.png"))
    assert masks and all((out / f).read_bytes() == (src / f).read_bytes() for f in masks)
    assert (out / "gt_source" / "point_cloud.ply").read_bytes() == (src / "point_cloud.ply").read_bytes()
    gt = read_ground_truth(out)
    assert gt.gaussian_ids.shape == (scene.gaussians.num_gaussians,)
    # the simulated models see the source scene's id maps: the trained scene's agent renders gt_source/
    agent = Agent(out, _field(out), grounder="sim", segmenter="sim", device="cpu", backend="torch")
    cams = agent.cameras[[0, 1]]
    want = GroundTruthOracle(read_ply(src / "point_cloud.ply"), np.load(src / "gaussian_ids.npy")).id_maps(
        cams
    )
    got = agent.engine.ground_truth.id_maps(cams)
    assert np.array_equal(got, want)


def _field(out: Path) -> Path:
    field = out.parent / "field"
    if not (field / "field.json").is_file():
        build_field(
            out,
            "sim:seed=0",
            field,
            device="cpu",
            backend="torch",
            progress=False,
            log=lambda s: None,
        )
    return field


def test_trained_track_end_to_end_one_query_scored(track) -> None:
    from realm.eval import read_dataset
    from realm.eval._runner import evaluate

    _, out = track
    agent = Agent(out, _field(out), grounder="sim:p=0,seed=0", segmenter="sim", device="cpu", backend="torch")
    ds = read_dataset(out)
    from PIL import Image

    area = {o: 0 for o in ds.objects}
    for (_, o), png in ds.gt_masks.items():
        area[o] += int((np.asarray(Image.open(png)) > 0).sum())
    obj = max(sorted(area), key=lambda o: area[o])  # the object the test views show largest
    one = {obj: [q for q in ds.prompts[obj] if q.kind == "explicit"][:1]}
    ev = evaluate(agent, dataclasses.replace(ds, objects=[obj], prompts=one))
    assert len(ev.queries) == 1
    q = ev.queries[0]
    # scored against the source scene's 2D test masks (the answer overlaps them). The quality of a
    # 3DGS of 80 CPU steps at 64x48 is not what this checks: its field is coarse (the query's mask here
    # covers a few % of the object; the benchmark's trained track measures quality at scale)
    assert q.found and 0.0 < q.miou <= 1.0, q
    meta = json.loads((out / "train.json").read_text())
    assert meta["steps"] == 80
