"""The synthetic-scene generator: determinism, counts, placement, ground truth files, prompts, loading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree

from realm.cli import main as cli_main
from realm.errors import ConfigError
from realm.render import render
from realm.scene import load_scene
from realm.sim import SynthConfig, generate_scene, load_ground_truth, write_contact_sheet, write_scene
from realm.sim._catalog import CATEGORIES
from realm.sim._prompts import KNOWLEDGE

# a reduced small preset: 24 train + 3 test views at 160x120 keep the module well under a minute
CFG = SynthConfig.preset("small", seed=3, num_train_views=24, num_test_views=3)
TINY = SynthConfig.preset(
    "small", seed=11, num_objects=4, width=64, height=48, num_train_views=3, num_test_views=1
)


@pytest.fixture(scope="module")
def synth():
    return generate_scene(CFG)


@pytest.fixture(scope="module")
def written(synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "scene"
    write_scene(synth, out, render_backend="torch", device="cpu", progress=False)
    return out


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------- in memory
def test_small_preset_has_the_documented_size():
    cfg = SynthConfig.preset("small")
    s = generate_scene(cfg)
    assert 6 <= len(s.objects) <= 8
    assert 15_000 <= s.gaussians.num_gaussians <= 25_000
    assert (len(s.train_cameras), len(s.test_cameras)) == (48, 6)
    assert set(s.train_cameras.width) == {160} and set(s.train_cameras.height) == {120}


def test_default_preset_size():
    s = generate_scene(SynthConfig.preset("default", seed=1, num_train_views=2, num_test_views=1))
    assert 8 <= len(s.objects) <= 12
    assert 30_000 <= s.gaussians.num_gaussians <= 80_000


def test_same_seed_same_scene_other_seed_other_scene(synth):
    again = generate_scene(CFG)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(synth.gaussians, name), getattr(again.gaussians, name)), name
    assert torch.equal(synth.gaussians.attributes["instance_id"], again.gaussians.attributes["instance_id"])
    assert np.array_equal(synth.cameras.world_to_cam, again.cameras.world_to_cam)
    assert synth.instances == again.instances and synth.prompts == again.prompts
    other = generate_scene(SynthConfig.preset("small", seed=4, num_train_views=12, num_test_views=3))
    assert other.gaussians.num_gaussians != synth.gaussians.num_gaussians or not torch.equal(
        other.gaussians.means, synth.gaussians.means
    )


def test_gaussians_are_opaque_thin_surfels_with_ids(synth):
    g = synth.gaussians
    assert g.sh_degree == CFG.sh_degree
    assert torch.allclose(g.opacities, torch.tensor(CFG.opacity), atol=1e-5)
    scales = g.scales
    assert torch.all(scales[:, 2] <= scales[:, :2].min(1).values)
    ids = g.attributes["instance_id"]
    assert ids.dtype == torch.int32 and ids.shape == (g.num_gaussians,)
    assert set(ids.unique().tolist()) == {i.id for i in synth.instances}
    assert [i.id for i in synth.instances] == list(range(1, len(synth.instances) + 1))
    for inst in synth.instances:
        sel = g.means[ids == inst.id].numpy()
        assert inst.num_gaussians == len(sel)
        np.testing.assert_allclose(sel.min(0), inst.bbox_min, atol=1e-4)
        np.testing.assert_allclose(sel.max(0), inst.bbox_max, atol=1e-4)
    names = [i.name for i in synth.instances]
    assert len(set(names)) == len(names)
    kinds = {i.kind for i in synth.instances}
    assert kinds == {"object", "furniture", "room"}
    assert {"floor", "table"} <= set(names) and sum(i.category == "wall" for i in synth.instances) == 4


def test_objects_rest_on_their_support_without_touching(synth):
    g = synth.gaussians
    ids = g.attributes["instance_id"].numpy()
    means = g.means.numpy().astype(np.float64)
    table_top = synth.instance("table").bbox_max[2]
    rug_z = synth.instance("rug").bbox_max[2]
    by_support: dict[str, list[np.ndarray]] = {}
    for o in synth.objects:
        pts = means[ids == o.id]
        z = table_top if o.support == "table" else rug_z
        assert pts[:, 2].min() >= z - 1e-4, o.name  # not sunk into its support
        assert pts[:, 2].min() <= z + 0.006, o.name  # standing on it
        by_support.setdefault(o.support, []).append(pts[:, :2])
    assert set(by_support) <= {"table", "floor"}
    for group in by_support.values():
        for i in range(len(group)):
            for j in range(i + 1, len(group)):
                gap = cKDTree(group[i]).query(group[j])[0].min()
                assert gap > 0.002, (i, j, gap)  # footprints apart: no two objects overlap


def test_catalogue_gives_variety_small_objects_and_lookalikes(synth):
    cats = [o.category for o in synth.objects]
    counts = {c: cats.count(c) for c in set(cats)}
    assert max(counts.values()) >= 2  # look-alike distractors
    for c, k in counts.items():
        if k >= 2:
            colours = [o.color_name for o in synth.objects if o.category == c]
            assert len(set(colours)) == k  # told apart by colour
    sizes = [max(np.subtract(o.bbox_max, o.bbox_min)) for o in synth.objects]
    assert min(sizes) < 0.065  # a small object of a few cm
    assert any(o.support == "floor" for o in synth.objects)


def test_prompts_cover_objects_and_are_unique(synth):
    assert set(synth.prompts) == {o.name for o in synth.objects}
    seen = {}
    for o in synth.objects:
        p = synth.prompts[o.name]
        assert p["explicit"] and p["implicit"]
        assert o.color_name in p["explicit"][0]
        group = [x for x in synth.objects if x.category == o.category]
        if len(group) > 1:
            assert any(o.color_name in q for q in p["implicit"])
        else:
            assert all(q in KNOWLEDGE[o.category].questions for q in p["implicit"])
        for q in p["explicit"] + p["implicit"]:
            assert q not in seen, (q, seen.get(q), o.name)
            seen[q] = o.name
    assert set(KNOWLEDGE) == set(CATEGORIES)


def test_cameras_orbit_the_table_looking_at_it(synth):
    table = synth.instance("table")
    centre = np.array(table.center)
    for cams in (synth.train_cameras, synth.test_cameras):
        c = cams.centers
        assert np.all(c[:, 2] >= CFG.camera_height[0] - 1e-9) and np.all(
            c[:, 2] <= CFG.camera_height[1] + 1e-9
        )
        outside = (np.abs(c[:, 0]) > table.bbox_max[0]) | (np.abs(c[:, 1]) > table.bbox_max[1])
        assert outside.all()
        to_table = centre - c
        to_table /= np.linalg.norm(to_table, axis=1, keepdims=True)
        assert np.all((cams.forward * to_table).sum(1) > np.cos(np.radians(35)))
        np.testing.assert_allclose(cams.fx, 160 / 2 / np.tan(np.radians(30)))
    angles = np.arctan2(synth.train_cameras.centers[:, 1], synth.train_cameras.centers[:, 0])
    assert np.ptp(np.unwrap(np.sort(angles))) > np.radians(300)  # all the way round


def test_bad_configs_are_refused():
    with pytest.raises(ConfigError):
        SynthConfig(num_objects=0)
    with pytest.raises(ConfigError):
        SynthConfig.preset("huge")
    with pytest.raises(ConfigError):
        generate_scene(SynthConfig.preset("small", num_objects=60, num_train_views=1, num_test_views=1))


# ----------------------------------------------------------------------------------- written folder
def test_written_layout(written, synth):
    names = list(synth.cameras.names)
    assert sorted(p.name for p in (written / "images").iterdir()) == sorted(names)
    assert sorted(p.name for p in (written / "images_train").iterdir()) == sorted(synth.train_cameras.names)
    assert sorted(p.name for p in (written / "gt_ids").iterdir()) == sorted(names)
    for n in synth.train_cameras.names:
        assert (written / "images_train" / n).read_bytes() == (written / "images" / n).read_bytes()
    for sub in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (written / "sparse" / "0" / sub).is_file()
    split = json.loads((written / "split.json").read_text())
    assert split == {"train": list(synth.train_cameras.names), "test": list(synth.test_cameras.names)}
    with Image.open(written / "images" / names[0]) as im:
        assert im.mode == "RGB" and im.size == (CFG.width, CFG.height)
    ids = np.load(written / "gaussian_ids.npy")
    assert ids.dtype == np.int32 and np.array_equal(ids, synth.instance_ids)
    inst = json.loads((written / "instances.json").read_text())
    assert [d["name"] for d in inst] == [i.name for i in synth.instances]
    for d in inst:
        assert set(d) >= {
            "id",
            "name",
            "category",
            "kind",
            "color",
            "num_gaussians",
            "bbox_min",
            "bbox_max",
            "center",
        }
    assert not [p for p in written.parent.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_loads_back_through_load_scene(written, synth):
    loaded = load_scene(written, check_images=True)
    assert loaded.gaussians is not None and loaded.gaussians.num_gaussians == synth.gaussians.num_gaussians
    assert torch.equal(loaded.gaussians.means, synth.gaussians.means)
    assert torch.allclose(loaded.gaussians.sh, synth.gaussians.sh)
    by_name = {n: i for i, n in enumerate(loaded.cameras.names)}
    cams = synth.cameras
    order = [by_name[n] for n in cams.names]
    np.testing.assert_allclose(loaded.cameras.world_to_cam[order], cams.world_to_cam, atol=1e-9)
    np.testing.assert_allclose(loaded.cameras.fx[order], cams.fx)
    assert loaded.points is not None and len(loaded.points) == min(
        CFG.num_points3d, synth.gaussians.num_gaussians
    )
    attrs = loaded.gaussians.attributes  # the PLY keeps the ids (extra property) and the normals
    assert np.array_equal(attrs["instance_id"].numpy(), synth.instance_ids)
    assert torch.equal(attrs["normals"], synth.gaussians.attributes["normals"])


def test_images_are_renders_of_the_scene(written, synth):
    cam = synth.cameras[[0]]
    out = render(
        synth.gaussians, cam, backgrounds=torch.tensor(CFG.background), depth="none", backend="torch"
    )
    expect = (out.colors[0].clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
    with Image.open(written / "images" / cam.names[0]) as im:
        got = np.asarray(im)
    assert np.abs(got.astype(int) - expect.astype(int)).max() <= 1
    assert got.std() > 10  # not a blank picture


def test_gt_ids_and_test_masks(written, synth):
    gt = load_ground_truth(written)
    assert [i.name for i in gt.objects] == [o.name for o in synth.objects]
    objects = {o.id: o.name for o in gt.objects}
    for view in gt.split["test"]:
        ids = gt.id_map(view)
        assert ids.dtype == np.uint16 and ids.shape == (CFG.height, CFG.width)
        assert (ids > 0).mean() > 0.95  # the room is closed: nearly every pixel sees something
        masks = gt.test_masks(view)
        present, counts = np.unique(ids, return_counts=True)
        expect = {
            objects[k]
            for k, c in zip(present, counts, strict=True)
            if k in objects and c >= CFG.min_mask_pixels
        }
        assert set(masks) == expect and expect
        for name, m in masks.items():
            assert m.any()
            assert np.array_equal(m, ids == gt.instance(name).id)
        with Image.open(written / "test_mask" / view[:-4] / f"{next(iter(masks))}.png") as im:
            assert im.mode == "L" and set(np.unique(np.asarray(im)).tolist()) <= {0, 255}


def test_every_object_is_seen_in_several_train_views(written, synth):
    gt = load_ground_truth(written)
    seen = {o.id: 0 for o in gt.objects}
    for view in gt.split["train"]:
        present, counts = np.unique(gt.id_map(view), return_counts=True)
        for k, c in zip(present.tolist(), counts.tolist(), strict=True):
            if k in seen and c >= CFG.min_mask_pixels:
                seen[k] += 1
    assert min(seen.values()) >= 3, {gt.instance(k).name: v for k, v in seen.items()}


def test_gt_id_map_is_the_argmax_of_one_hot_features(written, synth):
    view = 1
    cam = synth.cameras[[view]]
    k = len(synth.instances)
    onehot = torch.nn.functional.one_hot(synth.gaussians.attributes["instance_id"].long() - 1, k).float()
    out = render(synth.gaussians, cam, features=onehot, rgb=False, depth="none", backend="torch")
    expect = torch.where(out.alpha[0, ..., 0] > CFG.gt_alpha_threshold, out.features[0].argmax(-1) + 1, 0)
    got = load_ground_truth(written).id_map(cam.names[0])
    assert (got == expect.numpy()).mean() > 0.999


def test_some_object_is_partly_hidden_by_another(written, synth):
    """Occlusion exists: an object's GT area in some view is well below its area rendered alone."""
    gt = load_ground_truth(written)
    ids = synth.gaussians.attributes["instance_id"]
    cams = synth.train_cameras
    maps = np.stack([gt.id_map(n) for n in cams.names])
    ratios = []
    for o in synth.objects:
        alone = render(synth.gaussians.subset(ids == o.id), cams, rgb=False, depth="none", backend="torch")
        full = (alone.alpha[..., 0] > CFG.gt_alpha_threshold).sum((1, 2)).numpy()
        visible = (maps == o.id).sum((1, 2))
        ok = full >= 30
        ratios += list(visible[ok] / full[ok])
    ratios = np.array(ratios)
    assert (ratios < 0.6).sum() >= 3  # several (object, view) pairs more than 40% hidden
    assert np.median(ratios) > 0.5  # ... while most views see most of each object


def test_contact_sheet(written, tmp_path):
    out = write_contact_sheet(written, tmp_path / "sheet.png", count=4, columns=2)
    with Image.open(out) as im:
        assert im.size == (2 * CFG.width + 2, 2 * 2 * CFG.height + 2)


def test_write_is_byte_identical_for_the_same_seed(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_scene(generate_scene(TINY), a, render_backend="torch", device="cpu", progress=False)
    write_scene(generate_scene(TINY), b, render_backend="torch", device="cpu", progress=False)
    fa, fb = files_of(a), files_of(b)
    assert fa.keys() == fb.keys() and len(fa) > 10
    assert [k for k in fa if fa[k] != fb[k]] == []


def test_write_is_atomic(tmp_path):
    synth = generate_scene(TINY)
    out = tmp_path / "scene"
    with pytest.raises(Exception):  # noqa: B017 - whatever the renderer raises for an unknown backend
        write_scene(synth, out, render_backend="no-such-backend", device="cpu", progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the folder nor a temporary one
    write_scene(synth, out, render_backend="torch", device="cpu", progress=False)
    with pytest.raises(ConfigError):
        write_scene(synth, out, render_backend="torch", device="cpu", progress=False)
    (out / "stale.txt").write_text("old")
    write_scene(synth, out, render_backend="torch", device="cpu", progress=False, overwrite=True)
    assert not (out / "stale.txt").exists() and (out / "point_cloud.ply").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli_scene"
    args = [
        "synth",
        str(out),
        "--preset",
        "small",
        "--seed",
        "5",
        "--objects",
        "3",
        "--resolution",
        "48",
        "36",
    ]
    args += [
        "--train-views",
        "2",
        "--test-views",
        "1",
        "--backend",
        "torch",
        "--device",
        "cpu",
        "--preview",
        str(tmp_path / "p.png"),
    ]
    assert cli_main(args) == 0
    gt = load_ground_truth(out)
    assert len(gt.objects) == 3 and len(gt.split["train"]) == 2 and len(gt.split["test"]) == 1
    assert gt.id_map(gt.split["test"][0]).shape == (36, 48)
    assert (tmp_path / "p.png").is_file()
    assert "3 objects" in capsys.readouterr().out
    assert cli_main(args) == 1  # exists: refused with a one-line error
