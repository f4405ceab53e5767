"""instant-ngp / nerfstudio transforms.json: the real fox capture, intrinsics fallbacks, writer, errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from realm.errors import SceneFormatError
from realm.scene import read_transforms, write_transforms


def test_fox_cameras(data_dir):
    path = data_dir / "fox" / "transforms.json"
    cams = read_transforms(path)
    assert len(cams) == 67
    assert set(cams.width) == {1080} and set(cams.height) == {1920}
    assert np.all(cams.fx == 1375.52) and np.all(cams.fy == 1374.49)
    assert np.all(cams.cx == 554.558) and np.all(cams.cy == 965.268)
    assert cams.distortion[0] == {
        "model": "OPENCV",
        "k1": 0.0578421,
        "k2": -0.0805099,
        "p1": -0.000980296,
        "p2": 0.00015575,
    }
    assert cams.names[0] == "0001.jpg" and all(p.is_file() for p in cams.image_paths)  # "images\\0001.jpg"
    # the file's OpenGL camera-to-world matrices come back exactly (up to float round-off)
    raw = np.array([f["transform_matrix"] for f in json.loads(path.read_text())["frames"]])
    assert np.allclose(cams.to_opengl_c2w(), raw, atol=1e-12)
    # every camera looks (OpenCV +z) towards the point nearest to all optical axes: it is in front of them
    centers, fwd = cams.centers, cams.forward
    proj = np.eye(3)[None] - fwd[:, :, None] * fwd[:, None, :]
    target = np.linalg.solve(proj.sum(0), np.einsum("cij,cj->i", proj, centers))
    depth = np.einsum("ci,ci->c", target - centers, fwd)
    assert np.all(depth > 0) and np.all(cams.world_to_cam[:, 2, :3] @ target + cams.world_to_cam[:, 2, 3] > 0)


def test_fox_round_trips_through_the_writer(data_dir, tmp_path):
    cams = read_transforms(data_dir / "fox" / "transforms.json")
    write_transforms(tmp_path / "transforms.json", cams, extra={"aabb_scale": 4})
    out = json.loads((tmp_path / "transforms.json").read_text())
    assert out["fl_x"] == 1375.52 and out["aabb_scale"] == 4 and "fl_x" not in out["frames"][0]
    back = read_transforms(tmp_path / "transforms.json", images_dir=data_dir / "fox" / "images")
    assert np.allclose(back.world_to_cam, cams.world_to_cam, atol=1e-12)
    assert back.distortion == cams.distortion and back.image_paths == cams.image_paths
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        assert np.array_equal(getattr(back, k), getattr(cams, k)), k


def test_camera_angle_fallback_and_image_size(tmp_path, write_images):
    write_images(tmp_path / "train", ["r_0.png", "r_1.png"], 40, 30)
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 4]
    frames = [{"file_path": f"./train/r_{i}", "transform_matrix": c2w.tolist()} for i in range(2)]
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    cams = read_transforms(tmp_path / "transforms.json")
    assert cams.width.tolist() == [40, 40] and cams.height.tolist() == [30, 30]
    assert np.allclose(cams.fx, 20 / math.tan(0.345)) and np.array_equal(cams.fx, cams.fy)
    assert np.all(cams.cx == 20) and np.all(cams.cy == 15) and cams.distortion[0] == {"model": "PINHOLE"}
    assert cams.image_paths[1] == tmp_path / "train" / "r_1.png"
    assert np.allclose(cams.centers[0], [0, 0, 4])
    assert np.allclose(cams.forward[0], [0, 0, -1])  # an OpenGL camera looks down its -z


def test_per_frame_intrinsics_override_and_write_per_frame(tmp_path, make_cameras):
    c2w = np.eye(4).tolist()
    data = {
        "fl_x": 100.0, "fl_y": 101.0, "w": 64, "h": 48, "camera_model": "OPENCV_FISHEYE", "k1": 0.1, "k4": 0.2,
        "frames": [
            {"file_path": "images/a.png", "transform_matrix": c2w},
            {"file_path": "images/b.png", "transform_matrix": c2w, "fl_x": 50.0, "w": 32, "h": 24, "cx": 15.0},
        ],
    }  # fmt: skip
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    cams = read_transforms(tmp_path / "transforms.json")
    assert cams.fx.tolist() == [100, 50] and cams.fy.tolist() == [101, 101] and cams.cx.tolist() == [32, 15]
    assert cams.cy.tolist() == [24, 12] and cams.width.tolist() == [64, 32]
    assert cams.distortion[1] == {"model": "OPENCV_FISHEYE", "k1": 0.1, "k4": 0.2}
    write_transforms(tmp_path / "out" / "transforms.json", cams)
    out = json.loads((tmp_path / "out" / "transforms.json").read_text())
    assert (
        "fl_x" not in out
        and out["frames"][1]["fl_x"] == 50
        and out["frames"][1]["camera_model"] == "OPENCV_FISHEYE"
    )
    assert out["frames"][0]["file_path"] == "images/a.png"  # the images lie outside out/: name under images/
    many = make_cameras(c=3)
    write_transforms(tmp_path / "m.json", many)
    back = read_transforms(tmp_path / "m.json")
    assert np.allclose(back.world_to_cam, many.world_to_cam, atol=1e-12) and np.array_equal(back.cx, many.cx)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "malformed JSON"),
        ('{"fl_x": 1}', "no 'frames' list"),
        ('{"fl_x": 1, "w": 2, "h": 2, "frames": [{"file_path": "a.png", "transform_matrix": [[1, 0], [0, 1]]}]}', r"frame 0: transform_matrix has shape \(2, 2\)"),
        ('{"w": 2, "h": 2, "frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}', "frame 0: no focal length"),
        ('{"fl_x": 1, "frames": [{"file_path": "gone.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}', "no 'w'/'h' and cannot read the image size"),
        ('{"frames": [{"transform_matrix": []}]}', "frame 0: needs 'file_path' and 'transform_matrix'"),
    ],
)  # fmt: skip
def test_errors(tmp_path, content, message):
    (tmp_path / "transforms.json").write_text(content)
    with pytest.raises(SceneFormatError, match=message):
        read_transforms(tmp_path / "transforms.json")
