"""load_scene: finding Gaussians, cameras and images in scene paths of every kind."""

from __future__ import annotations

import numpy as np
import pytest

from realm.errors import SceneFormatError
from realm.scene import load_scene, missing_images, write_colmap, write_ply, write_transforms


@pytest.fixture
def capture(tmp_path, make_cameras, write_images):
    """A COLMAP capture folder: sparse/0 (PINHOLE, 64x48) and images/."""
    cams = make_cameras(c=5)
    write_colmap(tmp_path / "sparse" / "0", cams)
    write_images(tmp_path / "images", cams.names, 64, 48)
    return tmp_path, cams


def test_capture_without_ply(capture):
    root, cams = capture
    scene = load_scene(root, check_images=True)
    assert scene.format == "colmap" and scene.gaussians is None and scene.ply_path is None
    assert scene.cameras_path == root / "sparse" / "0" and scene.images_dir == root / "images"
    assert scene.cameras.names == cams.names and scene.cameras.image_paths[3] == root / "images" / "0003.png"
    assert np.allclose(scene.cameras.world_to_cam, cams.world_to_cam, atol=1e-12) and scene.notes == ()
    assert load_scene(root / "sparse" / "0" / "images.bin").root == root  # a COLMAP file as the path


def test_ply_beside_colmap_and_direct_ply_path(capture, make_scene):
    root, _ = capture
    write_ply(root / "point_cloud.ply", make_scene(n=12, sh_degree=2))
    for target in (root, root / "point_cloud.ply"):
        scene = load_scene(target)
        assert (
            scene.format == "3dgs-ply+colmap"
            and scene.root == root
            and scene.ply_path == root / "point_cloud.ply"
        )
        assert (
            scene.gaussians.num_gaussians == 12 and scene.gaussians.sh_degree == 2 and len(scene.cameras) == 5
        )
    (root / "sparse" / "0").rename(root / "sparse_tmp")
    (root / "sparse").rmdir()
    (root / "sparse_tmp").rename(root / "sparse")  # sparse/ holding the model itself
    assert load_scene(root).cameras_path == root / "sparse"


def test_transforms_with_splat_ply_and_ply_choice(tmp_path, make_cameras, make_scene, write_images):
    cams = make_cameras(c=3)
    write_images(tmp_path / "images", cams.names, 64, 48)
    cams.image_paths[:] = [tmp_path / "images" / n for n in cams.names]
    write_transforms(tmp_path / "transforms.json", cams, extra={"ply_file_path": "sparse_pc.ply"})
    header = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
    header += "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    (tmp_path / "sparse_pc.ply").write_text(header + "0 1 2 10 20 30\n3 4 5 40 50 60\n")  # a point cloud
    write_ply(tmp_path / "scene.ply", make_scene(n=7))  # the only 3DGS PLY
    scene = load_scene(tmp_path)
    assert scene.format == "3dgs-ply+transforms.json" and scene.images_dir == tmp_path / "images"
    assert scene.ply_path == tmp_path / "scene.ply" and scene.points.rgb.tolist() == [
        [10, 20, 30],
        [40, 50, 60],
    ]
    write_ply(tmp_path / "splat.ply", make_scene(n=9))  # nerfstudio's export name wins
    assert load_scene(tmp_path).gaussians.num_gaussians == 9
    (tmp_path / "splat.ply").rename(tmp_path / "other.ply")
    with pytest.raises(SceneFormatError, match=r"several 3DGS PLY files \(other\.ply, scene\.ply\)"):
        load_scene(tmp_path)


def test_missing_images_only_fail_when_required(capture):
    root, _ = capture
    (root / "images" / "0002.png").unlink()
    scene = load_scene(root)
    assert missing_images(scene.cameras) == [2]
    with pytest.raises(
        SceneFormatError, match=r"images: 1 of 5 images the cameras reference are missing \(0002\.png"
    ):
        load_scene(root, check_images=True)


def test_downscaled_images_rescale_cameras(capture, write_images):
    root, cams = capture
    write_images(root / "images_2", cams.names, 32, 24)
    scene = load_scene(root, images="images_2")
    assert scene.images_dir == root / "images_2" and scene.cameras.width.tolist() == [32] * 5
    assert np.allclose(scene.cameras.fx, cams.fx / 2) and np.allclose(scene.cameras.cy, cams.cy / 2)
    assert scene.notes == ("5 cameras rescaled from 64x48 to the images' 32x24",)
    assert load_scene(root, images="images_2", match_images=False).cameras.width.tolist() == [64] * 5
    write_images(root / "square", cams.names, 32, 32)
    with pytest.raises(SceneFormatError, match=r"0000\.png: image is 32x32 but its camera is 64x48"):
        load_scene(root, images="square")
    with pytest.raises(SceneFormatError, match="images folder does not exist"):
        load_scene(root, images="images_8")


def test_cup_with_quarter_images(data_dir):
    full = load_scene(data_dir / "cup_colmap", check_images=True)
    quarter = load_scene(data_dir / "cup_colmap", images="images_4", check_images=True)
    assert (
        len(quarter.cameras) == 77
        and set(quarter.cameras.width) == {200}
        and set(quarter.cameras.height) == {150}
    )
    assert np.allclose(quarter.cameras.fx, full.cameras.fx / 4) and np.all(quarter.cameras.cx == 100)
    assert quarter.cameras.image_paths[0].parent.name == "images_4" and len(quarter.points) == 9262


def test_no_cameras_and_bad_paths(tmp_path, make_scene, make_cameras):
    write_ply(tmp_path / "point_cloud.ply", make_scene(n=4))
    with pytest.raises(SceneFormatError, match="no cameras found"):
        load_scene(tmp_path)
    bare = load_scene(tmp_path / "point_cloud.ply", require_cameras=False)
    assert bare.format == "3dgs-ply" and len(bare.cameras) == 0 and bare.gaussians.num_gaussians == 4
    with pytest.raises(SceneFormatError, match="no such file or folder"):
        load_scene(tmp_path / "nothing")
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(SceneFormatError, match="not a scene file"):
        load_scene(tmp_path / "notes.txt")
    write_colmap(tmp_path / "elsewhere", make_cameras(c=2))
    scene = load_scene(tmp_path, cameras=tmp_path / "elsewhere")
    assert scene.format == "3dgs-ply+colmap" and len(scene.cameras) == 2
    with pytest.raises(SceneFormatError, match="not a cameras source"):
        load_scene(tmp_path, cameras=tmp_path)


def test_fit_max_side_downscales_each_camera_to_its_own_bound():
    from realm.scene import Cameras

    eye = np.eye(4)[None].repeat(2, 0)
    cams = Cameras(
        world_to_cam=eye,
        fx=np.array([100.0, 50.0]),
        fy=np.array([100.0, 50.0]),
        cx=np.array([320.0, 80.0]),
        cy=np.array([240.0, 60.0]),
        width=np.array([640, 160]),
        height=np.array([480, 120]),
        names=["big", "small"],
    )
    fit = cams.fit_max_side(320)
    assert fit.width.tolist() == [320, 160] and fit.height.tolist() == [240, 120]  # never upscaled
    assert fit.fx.tolist() == [50.0, 50.0] and fit.cx.tolist() == [160.0, 80.0]
    assert cams.fit_max_side(1000) is cams
