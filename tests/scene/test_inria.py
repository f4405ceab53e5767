"""INRIA 3DGS training output: iteration PLYs, cameras.json, cfg_args' source images."""

from __future__ import annotations

import json

import numpy as np
import pytest

from realm.errors import SceneFormatError
from realm.scene import load_scene, read_inria_cameras, write_inria_cameras, write_ply


def _inria_cameras_json(path, cams) -> None:
    """What the INRIA code's ``camera_to_JSON`` writes: c2w rotation rows, centre, fx, fy, name stem."""
    entries = []
    for i in range(len(cams)):
        rt = cams.world_to_cam[i]  # Rt = [R | T] is world-to-camera
        c2w = np.linalg.inv(rt)
        entries.append(
            {
                "id": i, "img_name": cams.names[i].rsplit(".", 1)[0], "width": int(cams.width[i]),
                "height": int(cams.height[i]), "position": c2w[:3, 3].tolist(),
                "rotation": [row.tolist() for row in c2w[:3, :3]], "fy": float(cams.fy[i]), "fx": float(cams.fx[i]),
            }
        )  # fmt: skip
    path.write_text(json.dumps(entries))


@pytest.fixture
def inria_output(tmp_path, make_scene, make_cameras, write_images):
    """``output/run`` trained from ``data/`` (images 64x48) at half resolution (cameras 32x24)."""
    cams = make_cameras(c=4, width=32, height=24)
    cams.cx[:], cams.cy[:] = 16, 12
    write_images(tmp_path / "data" / "images", cams.names, 64, 48)
    run = tmp_path / "output" / "run"
    for it, n in ((7000, 10), (30000, 20)):  # numerically, not lexically, highest
        write_ply(run / "point_cloud" / f"iteration_{it}" / "point_cloud.ply", make_scene(n=n, seed=it))
    _inria_cameras_json(run / "cameras.json", cams)
    (run / "cfg_args").write_text(
        f"Namespace(data_device='cuda', depths='', eval=False, images='images', model_path='{run}', resolution=2, "
        f"sh_degree=3, source_path='{tmp_path / 'data'}', train_test_exp=False, white_background=False)"
    )
    dtype = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    pts = np.zeros(5, dtype)
    pts["x"] = np.arange(5)
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
    header += "".join(f"property {'float' if dtype[c].kind == 'f' else 'uchar'} {c}\n" for c in dtype.names)
    (run / "input.ply").write_bytes((header + "end_header\n").encode() + pts.tobytes())
    return run, cams


def test_inria_output_folder(inria_output, tmp_path):
    run, cams = inria_output
    for target in (run, run / "point_cloud" / "iteration_7000" / "point_cloud.ply"):
        scene = load_scene(target, match_images=False, check_images=True)
        assert (
            scene.format == "inria-output"
            and scene.root == run
            and scene.cameras_path == run / "cameras.json"
        )
        assert scene.images_dir == tmp_path / "data" / "images" and len(scene.points) == 5
    assert scene.ply_path == run / "point_cloud" / "iteration_7000" / "point_cloud.ply"  # the file given
    assert (
        load_scene(run).ply_path.parent.name == "iteration_30000"
        and load_scene(run).gaussians.num_gaussians == 20
    )
    got = scene.cameras
    assert np.allclose(got.world_to_cam, cams.world_to_cam, atol=1e-12)
    assert (
        np.array_equal(got.fx, cams.fx)
        and np.all(got.cx == 16)
        and got.names == ["0000", "0001", "0002", "0003"]
    )
    assert got.image_paths[2] == tmp_path / "data" / "images" / "0002.png"
    rescaled = load_scene(run)  # trained with -r 2: cameras are 32x24, the source images 64x48
    assert rescaled.cameras.width.tolist() == [64] * 4 and np.allclose(rescaled.cameras.fx, 2 * cams.fx)
    assert rescaled.notes == ("4 cameras rescaled from 32x24 to the images' 64x48",)


def test_write_inria_cameras_round_trips(tmp_path, make_cameras):
    cams = make_cameras(c=3, width=40, height=30)
    cams.cx[:], cams.cy[:] = 20, 15
    write_inria_cameras(tmp_path / "cameras.json", cams)
    back = read_inria_cameras(tmp_path / "cameras.json")
    assert np.allclose(back.world_to_cam, cams.world_to_cam, atol=1e-12)
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        assert np.array_equal(getattr(back, k), getattr(cams, k)), k
    assert json.loads((tmp_path / "cameras.json").read_text())[1]["img_name"] == "0001"


def test_bad_cameras_json(tmp_path):
    (tmp_path / "cameras.json").write_text(json.dumps([{"id": 0, "img_name": "a", "width": 4, "height": 3}]))
    with pytest.raises(SceneFormatError, match="camera 0: missing position rotation fx fy"):
        read_inria_cameras(tmp_path / "cameras.json")
    (tmp_path / "cameras.json").write_text(json.dumps({"frames": []}))
    with pytest.raises(SceneFormatError, match="expected a list"):
        read_inria_cameras(tmp_path / "cameras.json")
