"""Dataset readers on tiny fixture scenes (LERF-Mask / our synthetic layout, and 3D-OVS) written here."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import realm.scene
from realm.errors import ConfigError, SceneFormatError
from realm.eval import (
    Query,
    SegDataset,
    cameras_from_llff,
    read_3dovs,
    read_dataset,
    read_lerf_mask,
    write_mask,
)
from realm.scene import Cameras

W, H = 8, 6


def _image(path: Path, seed: int, size: tuple[int, int] = (W, H)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3)).astype(np.uint8)
    Image.fromarray(rgb).save(path)


def _box(y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


MASKS = {
    ("frame_00003", "green apple"): _box(0, 3, 0, 3),
    ("frame_00003", "mug"): _box(2, 6, 4, 8),
    ("frame_00004", "mug"): _box(1, 4, 3, 7),
}
PROMPTS = {
    "green apple": {"explicit": "the green apple", "implicit": ["what fruit could I eat?", "something sour"]},
    "mug": "the mug",
}


def make_lerf(root: Path, *, split: dict | None = None, prompts: dict | None = PROMPTS) -> Path:
    """GG's LERF-Mask layout: 4 images, 2 in images_train/, masks for views 3 and 4."""
    for i in range(1, 5):
        _image(root / "images" / f"frame_{i:05d}.jpg", i)
    for i in (1, 2):
        (root / "images_train").mkdir(parents=True, exist_ok=True)
        shutil.copy(root / "images" / f"frame_{i:05d}.jpg", root / "images_train")
    (root / "sparse" / "0").mkdir(parents=True)
    for (view, obj), m in MASKS.items():
        write_mask(root / "test_mask" / view / f"{obj}.png", m)
    if split is not None:
        (root / "split.json").write_text(json.dumps(split))
    if prompts is not None:
        (root / "prompts.json").write_text(json.dumps(prompts))
    return root


def test_read_lerf_mask_every_field(tmp_path):
    root = make_lerf(tmp_path / "figurines")
    ds = read_dataset(root)
    assert isinstance(ds, SegDataset)
    assert ds.root == root and ds.scene_path == root and ds.layout == "lerf_mask"
    views = [f"frame_{i:05d}" for i in range(1, 5)]
    assert ds.views == views
    assert ds.image_paths == {v: root / "images" / f"{v}.jpg" for v in views}
    assert ds.train_views == views[:2]
    assert ds.test_views == views[2:]
    assert ds.objects == ["green apple", "mug"]
    assert ds.gt_masks == {(v, o): root / "test_mask" / v / f"{o}.png" for v, o in MASKS}
    for (v, o), m in MASKS.items():
        np.testing.assert_array_equal(ds.gt_mask(v, o), m)
    with pytest.raises(KeyError, match="green apple"):
        ds.gt_mask("frame_00004", "green apple")
    assert ds.objects_in("frame_00003") == ["green apple", "mug"]
    assert ds.objects_in("frame_00004") == ["mug"]
    assert ds.prompt_file == root / "prompts.json"
    assert ds.prompts == {
        "green apple": [
            Query("the green apple", "explicit"),
            Query("what fruit could I eat?", "implicit"),
            Query("something sour", "implicit"),
        ],
        "mug": [Query("the mug", "explicit")],
    }
    assert ds.queries("implicit") == [
        ("green apple", Query("what fruit could I eat?", "implicit")),
        ("green apple", Query("something sour", "implicit")),
    ]
    assert len(ds.queries()) == 4
    assert ds.cameras is None and ds.near_far is None
    assert ds.view_indices(["frame_00004", "frame_00001"]) == [3, 0]
    with pytest.raises(SceneFormatError):
        ds.view_indices(["frame_00009"])


def test_lerf_without_prompt_file_uses_object_names(tmp_path):
    ds = read_lerf_mask(make_lerf(tmp_path / "s", prompts=None))
    assert ds.prompt_file is None
    assert ds.prompts == {"green apple": [Query("green apple")], "mug": [Query("mug")]}
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"mug": ["a cup", "coffee cup"]}))
    ds = read_lerf_mask(tmp_path / "s", prompts=other)
    assert ds.prompt_file == other
    assert ds.prompts["mug"] == [Query("a cup"), Query("coffee cup")]
    assert ds.prompts["green apple"] == [Query("green apple")]


def test_split_json_overrides_images_train(tmp_path):
    split = {"train": ["frame_00002.jpg", "frame_00001"], "test": ["frame_00003", "frame_00004.jpg"]}
    root = make_lerf(tmp_path / "s", split=split)
    shutil.rmtree(root / "images_train")
    ds = read_lerf_mask(root)
    assert ds.train_views == ["frame_00001", "frame_00002"]
    assert ds.test_views == ["frame_00003", "frame_00004"]


def _break_lerf(root: Path, how: str) -> str:
    """Damage a LERF scene; returns a regex the error message must match."""
    if how == "no_images":
        shutil.rmtree(root / "images")
        return "images: missing folder"
    if how == "no_test_mask":
        shutil.rmtree(root / "test_mask")
        return "test_mask: missing folder"
    if how == "no_split":
        shutil.rmtree(root / "images_train")
        return "images_train: missing folder"
    if how == "mask_view_not_an_image":
        write_mask(root / "test_mask" / "frame_00099" / "mug.png", np.ones((H, W), bool))
        return "frame_00099.*not among the images"
    if how == "garbage_png":
        (root / "test_mask" / "frame_00004" / "mug.png").write_bytes(b"\x89PNG garbage")
        return "mug.png: unreadable mask image"
    if how == "truncated_png":
        p = root / "test_mask" / "frame_00003" / "mug.png"
        p.write_bytes(p.read_bytes()[:-20])
        return "mug.png: unreadable mask image"
    if how == "train_view_not_an_image":
        _image(root / "images_train" / "frame_00077.jpg", 0)
        return "frame_00077.*not among the images"
    if how == "masked_view_not_test_in_split":
        (root / "split.json").write_text(json.dumps({"train": ["frame_00001"], "test": ["frame_00003"]}))
        return r"\['frame_00004'\] have masks but are not test views"
    if how == "bad_split_json":
        (root / "split.json").write_text(json.dumps({"train": ["frame_00001"]}))
        return "split.json: expected"
    if how == "split_unknown_view":
        (root / "split.json").write_text(
            json.dumps({"train": ["nope"], "test": ["frame_00003", "frame_00004"]})
        )
        return "split.json: view 'nope' is not among the images"
    raise AssertionError(how)


@pytest.mark.parametrize(
    "how",
    [
        "no_images",
        "no_test_mask",
        "no_split",
        "mask_view_not_an_image",
        "garbage_png",
        "truncated_png",
        "train_view_not_an_image",
        "masked_view_not_test_in_split",
        "bad_split_json",
        "split_unknown_view",
    ],
)
def test_lerf_format_errors_are_one_line(tmp_path, how):
    root = make_lerf(tmp_path / "s")
    pattern = _break_lerf(root, how)
    with pytest.raises(SceneFormatError, match=pattern) as info:
        read_lerf_mask(root)
    assert "\n" not in str(info.value)


def test_unknown_prompt_object_is_a_config_error(tmp_path):
    root = make_lerf(tmp_path / "s", prompts={"mug": "the mug", "teapot": "the teapot"})
    with pytest.raises(ConfigError, match=r"prompts.json: prompt for unknown object 'teapot'"):
        read_lerf_mask(root)


def test_read_dataset_unknown_layout(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(SceneFormatError, match="unknown layout"):
        read_dataset(tmp_path)
    with pytest.raises(SceneFormatError, match="does not exist"):
        read_dataset(tmp_path / "nope")


def test_lerf_load_cameras_orders_scene_cameras_by_view(tmp_path, monkeypatch):
    root = make_lerf(tmp_path / "s", prompts=None)
    ds = read_lerf_mask(root)
    names = ["frame_00003.jpg", "frame_00001.jpg", "frame_00004.jpg", "frame_00002.jpg"]
    w2c = np.tile(np.eye(4), (4, 1, 1))
    w2c[:, 0, 3] = [3, 1, 4, 2]
    cams = Cameras(world_to_cam=w2c, fx=5, fy=5, cx=4, cy=3, width=W, height=H, names=names)
    calls = []

    def fake_load_scene(path):
        calls.append(Path(path))
        return cams

    monkeypatch.setattr(realm.scene, "load_scene", fake_load_scene, raising=False)
    got = ds.load_cameras()
    assert calls == [root]
    assert got.names == [f"frame_{i:05d}.jpg" for i in range(1, 5)]
    np.testing.assert_array_equal(got.world_to_cam[:, 0, 3], [1, 2, 3, 4])
    monkeypatch.setattr(realm.scene, "load_scene", lambda p: cams[[0, 1]], raising=False)
    with pytest.raises(SceneFormatError, match="no camera for views"):
        ds.load_cameras()


def test_lerf_load_cameras_from_a_real_colmap_model(tmp_path):
    write_colmap = getattr(realm.scene, "write_colmap", None)
    if write_colmap is None or not hasattr(realm.scene, "load_scene"):
        pytest.skip("realm.scene COLMAP reader/writer not available yet")
    root = make_lerf(tmp_path / "s", prompts=None)
    order = [2, 0, 3, 1]  # COLMAP image order differs from the sorted views
    w2c = np.tile(np.eye(4), (4, 1, 1))
    w2c[:, 2, 3] = [float(i + 1) for i in order]
    cams = Cameras(
        world_to_cam=w2c,
        fx=7,
        fy=7,
        cx=4,
        cy=3,
        width=W,
        height=H,
        names=[f"frame_{i + 1:05d}.jpg" for i in order],
    )
    points = realm.scene.PointCloud(xyz=np.zeros((2, 3)), rgb=np.zeros((2, 3), np.uint8))
    write_colmap(root / "sparse" / "0", cams, points=points)
    got = read_lerf_mask(root).load_cameras()
    assert got.names == [f"frame_{i:05d}.jpg" for i in range(1, 5)]
    np.testing.assert_allclose(got.world_to_cam[:, 2, 3], [1, 2, 3, 4])
    np.testing.assert_allclose(got.fx, 7.0)


# ------------------------------------------------------------------------------------------- 3D-OVS
def _llff_row(down, right, back, centre, hwf, near_far) -> np.ndarray:
    m = np.stack([down, right, back, centre, hwf], axis=1).astype(np.float64)  # (3, 5)
    return np.concatenate([m.reshape(-1), near_far])


def test_cameras_from_llff_hand_pose():
    # A camera at (1, 2, 3) looking along world +y with world +z up: right = +x, down = -z, back = -y.
    row = _llff_row([0, 0, -1], [1, 0, 0], [0, -1, 0], [1, 2, 3], [12, 16, 20], [0.5, 9.0])
    cams, near_far = cameras_from_llff(row[None])
    # OpenCV camera-to-world columns: x = right, y = down, z = forward; world-to-camera by hand:
    # R^T = [[1,0,0],[0,0,-1],[0,1,0]], -R^T t = -(1, -3, 2).
    expected = np.array([[1, 0, 0, -1], [0, 0, -1, 3], [0, 1, 0, -2], [0, 0, 0, 1]], np.float64)
    np.testing.assert_allclose(cams.world_to_cam[0], expected, atol=1e-12)
    assert (cams.fx[0], cams.fy[0], cams.cx[0], cams.cy[0]) == (20, 20, 8, 6)
    assert (cams.width[0], cams.height[0]) == (16, 12)
    np.testing.assert_array_equal(near_far, [[0.5, 9.0]])
    # A point 3 m ahead, 1 m right and 0.5 m below the camera projects right of and below the centre.
    p = np.array([1 + 1.0, 2 + 3.0, 3 - 0.5, 1.0])
    x, y, z = (cams.world_to_cam[0] @ p)[:3]
    assert (x, y, z) == pytest.approx((1.0, 0.5, 3.0))
    # Downscaled images: intrinsics follow the image size.
    half, _ = cameras_from_llff(row[None], image_sizes=[(8, 6)])
    assert (half.fx[0], half.fy[0], half.cx[0], half.cy[0], half.width[0], half.height[0]) == (
        10,
        10,
        4,
        3,
        8,
        6,
    )


def test_cameras_from_llff_agrees_with_opengl_route():
    g = np.random.default_rng(3)
    rows = []
    for _ in range(5):
        q, _ = np.linalg.qr(g.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))  # a rotation; its columns are LLFF's down, right, back
        rows.append(_llff_row(q[:, 0], q[:, 1], q[:, 2], g.normal(size=3), [12, 16, 20], [1, 2]))
    pb = np.stack(rows)
    cams, _ = cameras_from_llff(pb)
    mats = pb[:, :15].reshape(-1, 3, 5)
    # NeRF's own fix-up: OpenGL [right, up, back] = [c1, -c0, c2].
    gl = np.concatenate([mats[:, :, 1:2], -mats[:, :, 0:1], mats[:, :, 2:4]], axis=2)
    ref = Cameras.from_opengl_c2w(gl, fx=20, fy=20, cx=8, cy=6, width=16, height=12)
    np.testing.assert_allclose(cams.world_to_cam, ref.world_to_cam, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(cams.world_to_cam[:, :3, :3]), 1.0)
    with pytest.raises(SceneFormatError, match=r"\(N, 17\)"):
        cameras_from_llff(pb[:, :15])


CLASSES = ["banana", "black bowl", "plate"]


def make_3dovs(
    root: Path, *, names: list[str] | None = None, folders: tuple[str, ...] = ("01", "03")
) -> Path:
    """3D-OVS layout: 5 images of 8x6, poses for 16x12, masks for two views."""
    names = names or [f"{i:02d}" for i in range(5)]
    for i, n in enumerate(names):
        _image(root / "images" / f"{n}.jpg", 10 + i)
    g = np.random.default_rng(0)
    rows = []
    for i in range(len(names)):
        q, _ = np.linalg.qr(g.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        rows.append(_llff_row(q[:, 0], q[:, 1], q[:, 2], [i, 0, 0], [12, 16, 20], [0.1 * (i + 1), 5.0]))
    np.save(root / "poses_bounds.npy", np.stack(rows))
    seg = root / "segmentations"
    seg.mkdir(parents=True)
    (seg / "classes.txt").write_text("banana\nblack bowl\n\nplate\n")
    for k, folder in enumerate(folders):
        for j, c in enumerate(CLASSES):
            write_mask(
                seg / folder / f"{c}.png",
                _box(j, j + 2, k, k + 3 + j) if c != "plate" else np.zeros((H, W), bool),
            )
    return root


def test_read_3dovs_every_field(tmp_path):
    root = make_3dovs(tmp_path / "bed")
    ds = read_dataset(root)
    assert ds.layout == "3dovs" and ds.root == root and ds.scene_path == root
    views = ["00", "01", "02", "03", "04"]
    assert ds.views == views
    assert ds.image_paths == {v: root / "images" / f"{v}.jpg" for v in views}
    assert ds.test_views == ["01", "03"]
    assert ds.train_views == ["00", "02", "04"]
    assert ds.objects == CLASSES
    assert ds.gt_masks == {
        (v, c): root / "segmentations" / v / f"{c}.png" for v in ("01", "03") for c in CLASSES
    }
    np.testing.assert_array_equal(ds.gt_mask("03", "black bowl"), _box(1, 3, 1, 5))
    assert not ds.gt_mask("01", "plate").any()
    assert ds.prompts == {c: [Query(c)] for c in CLASSES} and ds.prompt_file is None
    cams = ds.load_cameras()
    assert cams is ds.cameras and len(cams) == 5
    assert cams.names == [f"{v}.jpg" for v in views]
    assert cams.image_paths == list(ds.image_paths.values())
    np.testing.assert_array_equal(cams.width, W)
    np.testing.assert_array_equal(cams.height, H)
    np.testing.assert_allclose(cams.fx, 10.0)  # focal 20 at 16 px wide -> 10 at 8 px
    np.testing.assert_allclose(cams.cx, 4.0)
    np.testing.assert_allclose(cams.cy, 3.0)
    np.testing.assert_allclose(cams.centers[:, 0], np.arange(5), atol=1e-12)
    np.testing.assert_allclose(ds.near_far, np.stack([0.1 * np.arange(1, 6), np.full(5, 5.0)], 1))
    assert read_3dovs(root, train_includes_test=True).train_views == views


def test_3dovs_folders_may_name_views_by_index(tmp_path):
    root = make_3dovs(
        tmp_path / "s", names=["IMG_a", "IMG_b", "IMG_c", "IMG_d", "IMG_e"], folders=("1", "IMG_e")
    )
    ds = read_3dovs(root)
    assert ds.test_views == ["IMG_b", "IMG_e"]
    assert ("IMG_b", "banana") in ds.gt_masks


def _break_3dovs(root: Path, how: str) -> str:
    seg = root / "segmentations"
    if how == "no_classes":
        (seg / "classes.txt").unlink()
        return "classes.txt: missing file"
    if how == "no_poses":
        (root / "poses_bounds.npy").unlink()
        return "poses_bounds.npy: missing file"
    if how == "pose_count":
        np.save(root / "poses_bounds.npy", np.zeros((4, 17)))
        return "4 poses for 5 images"
    if how == "pose_shape":
        np.save(root / "poses_bounds.npy", np.zeros((5, 15)))
        return r"expected shape \(N, 17\)"
    if how == "missing_class_mask":
        (seg / "03" / "plate.png").unlink()
        return r"03: no mask for classes \['plate'\]"
    if how == "unknown_class_mask":
        write_mask(seg / "01" / "teapot.png", np.ones((H, W), bool))
        return r"masks for classes \['teapot'\] not listed"
    if how == "view_not_an_image":
        shutil.copytree(seg / "01", seg / "17")
        return "17: masks of a view that is not among the images"
    if how == "same_view_twice":
        shutil.copytree(seg / "01", seg / "1")
        return "a second mask folder for view '01'"
    if how == "garbage_png":
        (seg / "01" / "banana.png").write_bytes(b"junk")
        return "banana.png: unreadable mask image"
    if how == "no_segmentations":
        shutil.rmtree(seg)
        return "segmentations: missing folder"
    raise AssertionError(how)


@pytest.mark.parametrize(
    "how",
    [
        "no_classes",
        "no_poses",
        "pose_count",
        "pose_shape",
        "missing_class_mask",
        "unknown_class_mask",
        "view_not_an_image",
        "same_view_twice",
        "garbage_png",
        "no_segmentations",
    ],
)
def test_3dovs_format_errors_are_one_line(tmp_path, how):
    root = make_3dovs(tmp_path / "s")
    pattern = _break_3dovs(root, how)
    with pytest.raises(SceneFormatError, match=pattern) as info:
        read_3dovs(root)
    assert "\n" not in str(info.value)


def test_3dovs_prompt_file(tmp_path):
    root = make_3dovs(tmp_path / "s")
    (root / "object_dict.json").write_text(json.dumps({"banana": {"implicit": "a yellow fruit for monkeys"}}))
    ds = read_3dovs(root)
    assert ds.prompt_file == root / "object_dict.json"
    assert ds.prompts["banana"] == [Query("a yellow fruit for monkeys", "implicit")]
    assert ds.prompts["plate"] == [Query("plate")]


def test_mask_folder_lists_view_object_pngs(tmp_path):
    from realm.eval import mask_folder

    root = make_lerf(tmp_path / "s", prompts=None)
    (root / "test_mask" / "frame_00003" / "notes.txt").write_text("ignored")
    (root / "test_mask" / ".cache").mkdir()
    assert mask_folder(root / "test_mask") == {(v, o): root / "test_mask" / v / f"{o}.png" for v, o in MASKS}
    with pytest.raises(SceneFormatError, match="missing mask folder"):
        mask_folder(tmp_path / "nope")
