"""COLMAP sparse models: the real cup capture, every camera model, binary <-> text, writers, errors."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest

from realm.errors import SceneFormatError
from realm.scene import ColmapCamera, ColmapImage, ColmapModel, PointCloud, read_colmap, write_colmap
from realm.scene._colmap import CAMERA_MODELS, qvec_to_rotmat, rotmat_to_qvec

FILES = ("cameras", "images", "points3D")


def _same_files(a, b, ext: str) -> bool:
    return all((a / f"{f}{ext}").read_bytes() == (b / f"{f}{ext}").read_bytes() for f in FILES)


def test_cup_model_reads_and_round_trips_bit_exact(data_dir, tmp_path):
    src = data_dir / "cup_colmap" / "sparse" / "0"
    model = read_colmap(src)
    assert len(model.cameras) == 77 and len(model.images) == 77 and len(model.points) == 9262
    assert {c.model for c in model.cameras.values()} == {"SIMPLE_PINHOLE"}
    assert {(c.width, c.height) for c in model.cameras.values()} == {(800, 600)}
    write_colmap(tmp_path / "bin", model)
    assert _same_files(src, tmp_path / "bin", ".bin")
    write_colmap(tmp_path / "txt", model, binary=False)
    text_model = read_colmap(tmp_path / "txt")
    write_colmap(tmp_path / "bin2", text_model)  # binary -> text -> binary
    assert _same_files(src, tmp_path / "bin2", ".bin")
    write_colmap(tmp_path / "txt2", text_model, binary=False)  # text -> text
    assert _same_files(tmp_path / "txt", tmp_path / "txt2", ".txt")


def test_cup_cameras_reproject_the_sfm_points(data_dir):
    """Our Cameras (OpenCV w2c from qvec/tvec, K) project each 3D point onto the keypoints observing it."""
    model = read_colmap(data_dir / "cup_colmap" / "sparse" / "0")
    cams = model.to_cameras(data_dir / "cup_colmap" / "images")
    assert cams.names == sorted(cams.names) and all(p.is_file() for p in cams.image_paths)
    assert np.all(cams.fx == cams.fy) and np.all(cams.cx == 400) and np.all(cams.cy == 300)
    by_id = {pid: i for i, pid in enumerate(model.points.ids)}
    errors = []
    for im in model.images:
        c = cams.names.index(im.name)
        seen = im.point3d_ids >= 0
        xyz = model.points.xyz[[by_id[p] for p in im.point3d_ids[seen]]]
        cam = xyz @ cams.world_to_cam[c, :3, :3].T + cams.world_to_cam[c, :3, 3]
        assert np.all(cam[:, 2] > 0)  # every observed point is in front of its camera (OpenCV +z)
        uv = cam[:, :2] / cam[:, 2:] * [cams.fx[c], cams.fy[c]] + [cams.cx[c], cams.cy[c]]
        errors.append(np.linalg.norm(uv - im.xys[seen], axis=1))
    errors = np.concatenate(errors)
    assert errors.size == model.points.track_lengths.sum()
    # the mean reprojection error matches the one COLMAP stored per point
    assert abs(errors.mean() - model.points.error.mean()) < 0.1 and np.median(errors) < 2.0


def _all_models() -> ColmapModel:
    rng = np.random.default_rng(0)
    cams, images = {}, []
    for mid, (name, pnames) in CAMERA_MODELS.items():
        params = np.array(
            [
                300.0 + mid
                if p.startswith("f")
                else 160.0
                if p == "cx"
                else 120.0
                if p == "cy"
                else rng.normal() * 0.01
                for p in pnames
            ]
        )
        cams[mid + 10] = ColmapCamera(mid + 10, name, 320, 240, params)
        q = rng.normal(size=4)
        m = int(rng.integers(0, 5))
        images.append(
            ColmapImage(mid + 100, q / np.linalg.norm(q), rng.normal(size=3), mid + 10, f"sub dir/img {mid}.png",
                        rng.uniform(0, 300, (m, 2)), rng.integers(-1, 3, m))
        )  # fmt: skip
    offsets = np.array([0, 2, 2, 5])
    points = PointCloud(
        xyz=rng.normal(size=(3, 3)), rgb=rng.integers(0, 255, (3, 3)), error=rng.uniform(0, 1, 3), ids=[7, 8, 12],
        track_offsets=offsets, track_image_ids=rng.integers(100, 112, 5), track_point2d_idx=rng.integers(0, 4, 5),
    )  # fmt: skip
    return ColmapModel(cams, images, points)


def test_every_camera_model_round_trips_binary_and_text(tmp_path):
    model = _all_models()
    write_colmap(tmp_path / "b", model)
    write_colmap(tmp_path / "t", model, binary=False)
    for folder in ("b", "t"):
        back = read_colmap(tmp_path / folder)
        assert list(back.cameras) == list(model.cameras)
        for cid, cam in model.cameras.items():
            assert back.cameras[cid].model == cam.model and np.array_equal(
                back.cameras[cid].params, cam.params
            )
        for a, b in zip(back.images, model.images, strict=True):
            assert (a.id, a.camera_id, a.name) == (b.id, b.camera_id, b.name)
            assert np.array_equal(a.qvec, b.qvec) and np.array_equal(a.xys, b.xys)
            assert np.array_equal(a.point3d_ids, b.point3d_ids)
        assert np.array_equal(back.points.track_image_ids, model.points.track_image_ids)
        assert np.array_equal(back.points.ids, model.points.ids) and np.array_equal(
            back.points.xyz, model.points.xyz
        )
    write_colmap(tmp_path / "b2", read_colmap(tmp_path / "t"))
    assert _same_files(tmp_path / "b", tmp_path / "b2", ".bin")
    cams = model.to_cameras(tmp_path / "images", sort_by_name=False)
    opencv = cams.names.index("sub dir/img 4.png")
    assert cams.distortion[opencv].keys() == {"model", "k1", "k2", "p1", "p2"}
    assert cams.distortion[opencv]["model"] == "OPENCV" and cams.fx[opencv] == 304 and cams.cy[opencv] == 120
    simple = cams.names.index("sub dir/img 2.png")  # SIMPLE_RADIAL: f -> fx = fy, k -> k1
    assert cams.fx[simple] == cams.fy[simple] == 302 and set(cams.distortion[simple]) == {"model", "k1"}
    assert cams.image_paths[opencv] == tmp_path / "images" / "sub dir" / "img 4.png"


def test_cameras_to_colmap_and_back(tmp_path, make_cameras):
    cams = make_cameras(c=6)
    write_colmap(tmp_path / "sparse" / "0", cams, points=PointCloud(np.ones((4, 3)), np.zeros((4, 3))))
    model = read_colmap(tmp_path / "sparse" / "0")
    assert {c.model for c in model.cameras.values()} == {"PINHOLE"} and len(model.points) == 4
    back = model.to_cameras()
    assert np.allclose(back.world_to_cam, cams.world_to_cam, atol=1e-12)
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        assert np.array_equal(getattr(back, k), getattr(cams, k)), k
    shared = make_cameras(c=4, distortion={"model": "OPENCV", "k1": 0.1, "p2": 0.01})
    shared.fx[:], shared.fy[:], shared.cx[:], shared.cy[:] = 60, 61, 32, 24
    model = ColmapModel.from_cameras(shared)
    assert len(model.cameras) == 1 and model.cameras[1].model == "OPENCV"
    assert model.cameras[1].param_dict() == {
        "fx": 60,
        "fy": 61,
        "cx": 32,
        "cy": 24,
        "k1": 0.1,
        "k2": 0,
        "p1": 0,
        "p2": 0.01,
    }


def test_rotation_conversions_invert():
    rng = np.random.default_rng(3)
    for q in rng.normal(size=(200, 4)):
        q = q / np.linalg.norm(q) * np.sign(q[0])
        assert np.allclose(rotmat_to_qvec(qvec_to_rotmat(q)), q, atol=1e-12)
    for q in ([1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]):  # 180-degree turns hit every branch
        r = qvec_to_rotmat(np.array(q, float))
        assert np.allclose(qvec_to_rotmat(rotmat_to_qvec(r)), r, atol=1e-15)


# ------------------------------------------------------------------ errors
def _binary_model(tmp_path, make_cameras):
    d = tmp_path / "m"
    cams = make_cameras(c=3)
    write_colmap(d, cams, points=PointCloud(np.ones((2, 3)), np.zeros((2, 3)), track_offsets=[0, 1, 3]))
    return d


def test_unknown_camera_model_is_named(tmp_path, make_cameras):
    d = _binary_model(tmp_path, make_cameras)
    data = bytearray((d / "cameras.bin").read_bytes())
    data[12:16] = struct.pack("<i", 42)  # model id of the first camera
    (d / "cameras.bin").write_bytes(bytes(data))
    with pytest.raises(SceneFormatError, match=r"cameras\.bin: camera 1: unknown COLMAP camera model id 42"):
        read_colmap(d)
    write_colmap(tmp_path / "t", make_cameras(c=2), binary=False)
    text = (tmp_path / "t" / "cameras.txt").read_text().replace("PINHOLE", "PINHOLE_X", 1)
    (tmp_path / "t" / "cameras.txt").write_text(text)
    with pytest.raises(
        SceneFormatError, match=r"cameras\.txt: camera 1: unknown COLMAP camera model 'PINHOLE_X'"
    ):
        read_colmap(tmp_path / "t")


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin"])
def test_truncated_binary_files(tmp_path, make_cameras, name):
    d = _binary_model(tmp_path, make_cameras)
    data = (d / name).read_bytes()
    (d / name).write_bytes(data[:-3])
    with pytest.raises(SceneFormatError, match=rf"{name}: truncated"):
        read_colmap(d)


def test_image_with_unknown_camera_and_missing_model(tmp_path, make_cameras):
    d = _binary_model(tmp_path, make_cameras)
    model = read_colmap(d)
    model.images[1].camera_id = 9
    write_colmap(tmp_path / "bad", model)
    with pytest.raises(
        SceneFormatError, match=r"images\.bin: image 2 '0001\.png' references unknown camera 9"
    ):
        read_colmap(tmp_path / "bad")
    shutil.rmtree(tmp_path / "bad")
    (tmp_path / "bad").mkdir()
    with pytest.raises(SceneFormatError, match="no COLMAP model here"):
        read_colmap(tmp_path / "bad")
