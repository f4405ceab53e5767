"""``realm render`` end to end on a scene written to disk, the id-map helper, and the colour maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _render_ref import random_cameras

from realm.cli import main
from realm.errors import ConfigError
from realm.render import colorize_depth, colorize_features, colorize_ids, render, render_id_map
from realm.render._colormap import id_palette
from realm.scene import GaussianScene, write_ply, write_transforms

Image = pytest.importorskip("PIL.Image")


def _two_blobs() -> tuple[GaussianScene, torch.Tensor]:
    """Two opaque clusters, left (id 3) and right (id 8), in front of a camera looking along +y."""
    g = torch.Generator().manual_seed(0)
    n = 400
    left = torch.randn(n, 3, generator=g) * 0.08 + torch.tensor([-0.35, 0.0, 0.0])
    right = torch.randn(n, 3, generator=g) * 0.08 + torch.tensor([0.35, 0.0, 0.0])
    sh = torch.zeros(2 * n, 1, 3)
    sh[:n, 0, 0] = 1.5  # red-ish left
    sh[n:, 0, 2] = 1.5  # blue-ish right
    ids = torch.cat([torch.full((n,), 3), torch.full((n,), 8)])
    scene = GaussianScene(
        means=torch.cat([left, right]),
        quats=torch.tensor([[1.0, 0, 0, 0]]).expand(2 * n, 4).clone(),
        log_scales=torch.full((2 * n, 3), -3.0),
        opacity_logits=torch.full((2 * n,), 3.0),
        sh=sh,
        attributes={"instance_id": ids.to(torch.int32), "feat": torch.randn(2 * n, 5, generator=g)},
    )
    return scene, ids


def _front_camera(w: int = 40, h: int = 30):
    from realm.scene import Cameras
    from realm.scene._cameras import look_at

    return Cameras(
        world_to_cam=look_at(np.array([0.0, -2.0, 0.0]), np.zeros(3)),
        fx=40.0,
        fy=40.0,
        cx=w / 2,
        cy=h / 2,
        width=w,
        height=h,
        names=["front.png"],
    )


def test_render_id_map_separates_objects() -> None:
    scene, ids = _two_blobs()
    cam = _front_camera()
    idmap = render_id_map(scene, cam, ids, backend="torch")
    assert idmap.shape == (1, 30, 40)
    assert set(torch.unique(idmap).tolist()) == {-1, 3, 8}
    # look_at: camera x is world -x here? find which side is which from projection, not assumption
    uv = render(scene, cam, backend="torch").meta["means2d"][0]
    left_px = int(uv[:400, 0].mean())
    right_px = int(uv[400:, 0].mean())
    assert idmap[0, 15, left_px] == 3 and idmap[0, 15, right_px] == 8
    assert idmap[0, 0, 0] == -1


def test_colorize_ids_is_stable_and_black_background() -> None:
    m = np.array([[-1, 0, 5], [5, 2, -1]])
    rgb = colorize_ids(m)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == 0).all() and (rgb[1, 2] == 0).all()
    assert (rgb[0, 2] == rgb[1, 0]).all()
    assert (colorize_ids(np.array([[5]]))[0, 0] == rgb[0, 2]).all()  # same id, same colour
    pal = id_palette(64)
    assert len({tuple(c) for c in pal}) == 64 and pal.max() > 200


def test_colorize_features_pca_and_mask() -> None:
    rs = np.random.default_rng(0)
    base = rs.normal(size=(20, 30, 1))
    feat = np.concatenate([base * 5.0, rs.normal(scale=0.01, size=(20, 30, 7))], -1)
    mask = np.ones((20, 30), bool)
    mask[:3] = False
    rgb = colorize_features(torch.tensor(feat), mask=mask)
    assert rgb.shape == (20, 30, 3) and rgb.dtype == np.uint8
    assert (rgb[:3] == 0).all()
    # the first principal component follows the dominant channel monotonically
    corr = np.corrcoef(rgb[3:, :, 0].ravel().astype(float), base[3:, :, 0].ravel())[0, 1]
    assert abs(corr) > 0.95
    grey = colorize_features(base[..., 0])
    assert (grey[..., 0] == grey[..., 1]).all() and grey.min() == 0 and grey.max() == 255
    d = colorize_depth(np.linspace(1, 2, 12).reshape(3, 4))
    assert d[0, 0, 0] > d[-1, -1, 0]  # near is bright


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scene")
    scene, _ = _two_blobs()
    write_ply(root / "point_cloud.ply", scene)
    cams = _front_camera()
    from realm.scene import Cameras

    other = random_cameras(1, seed=1, width=40, height=30)
    other.names = ["side.png"]
    write_transforms(root / "transforms.json", Cameras.concat([cams, other]))
    return root


def test_cli_render_rgb_depth_and_features(scene_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.png"
    assert main(["render", str(scene_dir), "--view", "front", "--out", str(out), "--backend", "torch"]) == 0
    img = np.asarray(Image.open(out))
    assert img.shape == (30, 40, 3)
    assert img[..., 0].max() > 150 and img[..., 2].max() > 150 and img[0, 0].max() == 0
    half = tmp_path / "half.png"
    assert (
        main(
            ["render", str(scene_dir), "--view", "0", "--scale", "0.5", "--out", str(half), "--show", "depth"]
        )
        == 0
    )
    assert np.asarray(Image.open(half)).shape == (15, 20, 3)
    ids = tmp_path / "ids.png"
    assert (
        main(["render", str(scene_dir), "--view", "0", "--features", "instance_id", "--out", str(ids)]) == 0
    )
    im = np.asarray(Image.open(ids)).reshape(-1, 3)
    colours = {tuple(c) for c in im}
    pal = id_palette(9)
    assert tuple(pal[3]) in colours and tuple(pal[8]) in colours and (0, 0, 0) in colours
    f = tmp_path / "f.png"
    assert main(["render", str(scene_dir), "--view", "1", "--features", "feat", "--out", str(f)]) == 0
    assert np.asarray(Image.open(f)).shape == (30, 40, 3)
    np.save(tmp_path / "score.npy", np.linspace(0, 1, 800).astype(np.float32))
    g = tmp_path / "g.png"
    assert main(["render", str(scene_dir), "--features", str(tmp_path / "score.npy"), "--out", str(g)]) == 0
    grey = np.asarray(Image.open(g))
    assert (grey[..., 0] == grey[..., 1]).all() and grey.max() > 200
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # atomic writes leave no temporaries


def test_cli_render_errors(scene_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "x.png"
    assert main(["render", str(scene_dir), "--view", "7", "--out", str(out)]) == 1
    assert "out of range" in capsys.readouterr().err
    assert main(["render", str(scene_dir), "--features", "nope", "--out", str(out)]) == 1
    assert "nope" in capsys.readouterr().err
    assert not out.exists()
    from realm.cli._render import pick_view

    with pytest.raises(ConfigError):
        pick_view(_front_camera(), "back")
