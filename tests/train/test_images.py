"""Image handling of the capture loader: alpha, 16 bit, EXIF orientation, size checks, undistortion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from realm.errors import SceneFormatError
from realm.scene import Cameras
from realm.train._data import _Undistorter, read_rgb


def test_rgba_is_composited_on_the_background(tmp_path: Path) -> None:
    a = np.zeros((6, 8, 4), np.uint8)
    a[..., 0] = 200
    a[:, :4, 3] = 255  # left half opaque red, right half transparent
    Image.fromarray(a, "RGBA").save(tmp_path / "x.png")
    rgb = read_rgb(tmp_path / "x.png", 8, 6, (0.0, 1.0, 0.0))
    assert rgb.dtype == np.uint8 and rgb.shape == (6, 8, 3)
    assert (rgb[:, :4] == [200, 0, 0]).all() and (rgb[:, 4:] == [0, 255, 0]).all()


def test_16_bit_png_is_scaled_to_8_bit(tmp_path: Path) -> None:
    a = np.full((5, 7), 65535, np.uint16)
    a[0, 0] = 257 * 10
    Image.fromarray(a).save(tmp_path / "x.png")
    rgb = read_rgb(tmp_path / "x.png", 7, 5, (0.0, 0.0, 0.0))
    assert rgb[0, 0].tolist() == [10, 10, 10] and rgb[1, 1].tolist() == [255, 255, 255]


def test_exif_orientation_applied_when_it_matches_the_camera(tmp_path: Path) -> None:
    a = np.zeros((4, 10, 3), np.uint8)
    a[0, 0] = 255
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[274] = 6  # rotate 90 degrees clockwise on display
    im.save(tmp_path / "x.jpg", exif=exif, quality=100)
    assert read_rgb(tmp_path / "x.jpg", 4, 10, (0, 0, 0)).shape == (10, 4, 3)  # camera is portrait
    assert read_rgb(tmp_path / "x.jpg", 10, 4, (0, 0, 0)).shape == (4, 10, 3)  # camera saw stored pixels
    with pytest.raises(SceneFormatError, match="not a rescale"):
        read_rgb(tmp_path / "x.jpg", 7, 7, (0, 0, 0))


def test_undistortion_inverts_opencv_distortion() -> None:
    import cv2

    w, h = 96, 72
    cam = Cameras(world_to_cam=np.eye(4), fx=80.0, fy=80.0, cx=w / 2, cy=h / 2, width=w, height=h)
    yy, xx = np.mgrid[0:h, 0:w]
    pinhole = np.stack([(np.sin(xx / 5.0) * 100 + 120), (np.cos(yy / 4.0) * 100 + 120), xx * 2], -1)
    pinhole = pinhole.astype(np.uint8)
    k = {"model": "OPENCV", "k1": -0.2, "k2": 0.05, "p1": 0.001, "p2": -0.001}
    # distort: each distorted pixel looks up the pinhole image where its undistorted ray lands
    K = cam.K()[0].copy()
    K[:2, 2] -= 0.5
    D = np.array([k["k1"], k["k2"], k["p1"], k["p2"]])
    pts = np.stack([xx, yy], -1).reshape(-1, 1, 2).astype(np.float64)
    und = cv2.undistortPoints(pts, K, D, P=K).reshape(h, w, 2).astype(np.float32)
    distorted = cv2.remap(
        pinhole, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    cam.distortion = [k]
    out, new, changed = _Undistorter(Path("cameras"))(distorted, cam)
    assert changed and new.distortion[0]["model"] == "PINHOLE"
    assert new.cx[0] == pytest.approx(w / 2) and new.cy[0] == pytest.approx(h / 2)
    # the undistorted image is the pinhole image seen with the new focal length: resample and compare
    s = new.fx[0] / 80.0
    M = np.array([[1 / s, 0, (1 - 1 / s) * (w / 2 - 0.5)], [0, 1 / s, (1 - 1 / s) * (h / 2 - 0.5)]])
    expect = cv2.warpAffine(pinhole, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    inner = (slice(8, h - 8), slice(8, w - 8))
    err = np.abs(out[inner].astype(float) - expect[inner].astype(float)).mean()
    assert err < 6.0, err  # vs ~40 for the distorted image itself
    assert np.abs(distorted[inner].astype(float) - expect[inner].astype(float)).mean() > 3 * err
