"""A capture for training: cameras sorted by name, images decoded once to uint8, undistorted to pinhole.

Every image is brought to the camera model the rasterizer draws -- a pinhole with its principal point at
the image centre (the INRIA ``cameras.json`` that the output carries stores no principal point) -- once,
at load:

* EXIF orientation: applied when it makes the image match its camera, else the stored pixels are used
  (COLMAP and instant-ngp read the stored pixels); neither matching is an error.
* Alpha (RGBA, LA, palette with transparency): composited onto the configured background.
* 16-bit (``I;16`` greyscale PNG): scaled to 8 bit; 16-bit RGB PNGs are read by Pillow as 8 bit.
* An image of another size than its camera: the camera is rescaled when the aspect ratio matches,
  else it is an error (so captures of mixed image sizes train, one image per step).
* Distortion (COLMAP SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, OPENCV_FISHEYE and the radial fisheyes)
  or an off-centre principal point: undistorted with OpenCV to a pinhole whose field of view keeps only
  valid pixels (``alpha = 0``) and whose principal point is the image centre. Such captures are marked
  ``resampled``: the trained scene carries copies of the undistorted images.
* ``data_factor``: area-downscaled (JPEGs decoded at reduced size) before undistortion, which then runs
  at the training resolution; intrinsics scaled to match.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from realm.errors import SceneFormatError
from realm.scene import Cameras, PointCloud, load_scene, missing_images

_CENTRE_SLACK_PX = 0.5
"""A principal point this close to the image centre counts as centred (no resampling)."""
_ASPECT_SLACK_PX = 1.0
"""An image whose size differs from its camera's is a uniform rescale when each side is off by at most this."""
_EXIF_ORIENTATION = 274
"""The EXIF tag holding the orientation."""
_PERSPECTIVE = {
    "PINHOLE": (),
    "SIMPLE_PINHOLE": (),
    "SIMPLE_RADIAL": ("k1",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
"""Perspective models OpenCV's ``initUndistortRectifyMap`` handles -> the coefficients they may carry."""
_FISHEYE = {
    "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"),
    "SIMPLE_RADIAL_FISHEYE": ("k1",),
    "RADIAL_FISHEYE": ("k1", "k2"),
}
"""Fisheye models OpenCV's ``cv2.fisheye`` handles -> their coefficients."""
_CV_ORDER = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
"""OpenCV's order of the perspective distortion coefficients."""


@dataclass
class Capture:
    """C cameras with their decoded images, split into training and held-out views."""

    cameras: Cameras
    """Pinhole cameras (centred principal point) at the training resolution, sorted by name."""
    images: list[Tensor]
    """Per camera a (H, W, 3) uint8 CPU tensor at the camera's size."""
    train: np.ndarray
    """Indices of the training views."""
    test: np.ndarray
    """Indices of the held-out views."""
    points: PointCloud | None
    """SfM points (COLMAP points3D, ``ply_file_path``) for initialisation, if any."""
    root: Path
    """The capture folder."""
    images_dir: Path | None
    """The folder of the original images."""
    resampled: bool
    """True when any image was undistorted or re-centred (the output then carries the images)."""
    notes: tuple[str, ...] = ()
    """What loading did, one line each."""


def load_capture(
    path: str | Path,
    *,
    data_factor: int = 1,
    test_every: int = 8,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    images: str | Path | None = None,
) -> Capture:
    """Load a capture folder (anything :func:`realm.scene.load_scene` reads cameras from) for training."""
    import cv2  # noqa: F401  (fail early, with the project's message, when OpenCV is missing)

    if data_factor < 1:
        raise SceneFormatError(path, f"data_factor must be >= 1, got {data_factor}")
    scene = load_scene(path, images=images)
    cams = scene.cameras
    where = scene.images_dir if scene.images_dir is not None else scene.root
    if len(cams) == 0:
        raise SceneFormatError(scene.cameras_path or scene.root, "the capture has no cameras")
    gone = missing_images(cams)
    if len(gone) == len(cams):
        raise SceneFormatError(where, f"none of the {len(cams)} images the cameras reference exists")
    if gone:
        shown = ", ".join(cams.names[i] for i in gone[:3])
        raise SceneFormatError(where, f"{len(gone)} of {len(cams)} images are missing ({shown}, ...)")
    cams = cams[np.argsort(np.array(cams.names), kind="stable")]
    undistorter = _Undistorter(scene.cameras_path or scene.root)
    out_cams, out_images, resampled = [], [], False
    for i in range(len(cams)):
        cam = cams[i]
        w, h = int(cam.width[0]), int(cam.height[0])
        tw, th = max(1, round(w / data_factor)), max(1, round(h / data_factor))
        image_path = cams.image_paths[i]
        assert image_path is not None, f"camera {cams.names[i]!r} has no image"
        img = read_rgb(Path(image_path), w, h, background, draft=(tw, th))
        if img.shape[:2] != (th, tw):
            img = _resize(img, tw, th)
        img, cam, changed = undistorter(img, cam.resized_to(tw, th))
        resampled |= changed
        out_cams.append(cam)
        out_images.append(torch.from_numpy(np.array(img, dtype=np.uint8, order="C")))
    cameras = Cameras.concat(out_cams)
    train, test = _split(scene.root, cameras.names, test_every)
    notes = list(scene.notes)
    if resampled:
        notes.append(f"images undistorted to pinhole ({', '.join(sorted(undistorter.models))})")
    return Capture(
        cameras=cameras,
        images=out_images,
        train=train,
        test=test,
        points=scene.points,
        root=scene.root,
        images_dir=scene.images_dir,
        resampled=resampled,
        notes=tuple(notes),
    )


# ------------------------------------------------------------------------------------------ image files
def read_rgb(
    path: Path,
    width: int,
    height: int,
    background: tuple[float, float, float],
    *,
    draft: tuple[int, int] | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (see the module notes for orientation, alpha and 16 bit).

    ``draft``: the size wanted in the end; JPEGs are then decoded at the smallest power-of-two reduction
    that is still at least that big (the image may come back smaller than its camera, same aspect)."""
    from PIL import Image, ImageOps

    im: Image.Image
    try:
        im = Image.open(path)
        if draft is not None and im.format == "JPEG" and im.getexif().get(_EXIF_ORIENTATION, 1) == 1:
            im.draft("RGB", draft)
        im.load()
    except (OSError, SyntaxError, ValueError) as e:
        raise SceneFormatError(path, f"cannot read the image ({type(e).__name__}: {e})") from None
    if im.getexif().get(_EXIF_ORIENTATION, 1) != 1:
        turned = ImageOps.exif_transpose(im)
        if _matches(turned.size, width, height) or not _matches(im.size, width, height):
            im = turned
    if not _matches(im.size, width, height):
        raise SceneFormatError(
            path, f"image is {im.size[0]}x{im.size[1]} but its camera is {width}x{height} (not a rescale)"
        )
    return _to_rgb8(im, path, background)


def _matches(size: tuple[int, int], width: int, height: int) -> bool:
    iw, ih = size
    return (
        abs(width * ih / height - iw) <= _ASPECT_SLACK_PX or abs(height * iw / width - ih) <= _ASPECT_SLACK_PX
    )


def _to_rgb8(im: Any, path: Path, background: tuple[float, float, float]) -> np.ndarray:
    mode = im.mode
    if mode.startswith("I;16") or mode == "I":
        a = np.asarray(im, dtype=np.float64)
        if a.max(initial=0) > 65535 or a.min(initial=0) < 0:
            raise SceneFormatError(path, f"{mode} image holds values outside 16 bit")
        g = np.round(a / 257.0).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=-1)
    if mode == "F":
        raise SceneFormatError(path, "floating-point images are not supported (convert to 8 or 16 bit)")
    if mode in ("RGBA", "LA", "PA", "RGBa", "La") or (mode == "P" and "transparency" in im.info):
        rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
        bg = np.asarray(background, np.float32)
        rgb = rgba[..., :3] * rgba[..., 3:] + bg * (1.0 - rgba[..., 3:])
        return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return np.asarray(im.convert("RGB"), dtype=np.uint8)


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    smaller = width < img.shape[1]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if smaller else cv2.INTER_LINEAR)


# ------------------------------------------------------------------------------------------ undistortion
class _Undistorter:
    """Undistorts (and re-centres) images to a centred pinhole; the OpenCV maps are cached per intrinsics."""

    def __init__(self, source: Path):
        self.source = source
        self.cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray] | None] = {}
        self.models: set[str] = set()

    def __call__(self, img: np.ndarray, cam: Cameras) -> tuple[np.ndarray, Cameras, bool]:
        import cv2

        dist = dict(cam.distortion[0])
        model = str(dist.pop("model", "PINHOLE"))
        w, h = int(cam.width[0]), int(cam.height[0])
        K = cam.K()[0]
        key = (model, tuple(sorted(dist.items())), tuple(K.ravel()), w, h)
        if key not in self.cache:
            self.cache[key] = self._maps(model, dist, K, w, h, cam.names[0])
        hit = self.cache[key]
        if hit is None:
            return img, cam, False
        newK, mx, my = hit
        self.models.add(model)
        out = cv2.remap(img, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        undistorted = Cameras(
            world_to_cam=cam.world_to_cam,
            fx=newK[0, 0],
            fy=newK[1, 1],
            cx=newK[0, 2],
            cy=newK[1, 2],
            width=np.asarray(w),
            height=np.asarray(h),
            distortion=[{"model": "PINHOLE"}],
            image_paths=cam.image_paths,
            names=cam.names,
        )
        return out, undistorted, True

    def _maps(
        self, model: str, dist: dict[str, Any], K: np.ndarray, w: int, h: int, name: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        import cv2

        known = _PERSPECTIVE.get(model, _FISHEYE.get(model))
        if known is None:
            names = ", ".join([*_PERSPECTIVE, *_FISHEYE])
            raise SceneFormatError(
                self.source,
                f"camera {name!r}: distortion model {model!r} cannot be undistorted (known: {names})",
            )
        coeffs = {k: float(v) for k, v in dist.items()}
        extra = sorted(k for k, v in coeffs.items() if k not in known and v != 0.0)
        if extra:
            raise SceneFormatError(self.source, f"camera {name!r}: {model} cannot carry coefficients {extra}")
        centred = abs(K[0, 2] - w / 2) <= _CENTRE_SLACK_PX and abs(K[1, 2] - h / 2) <= _CENTRE_SLACK_PX
        if not any(coeffs.values()) and centred:
            return None
        Kcv = K.copy()
        Kcv[0, 2] -= 0.5  # realm (and COLMAP) put the top-left pixel centre at (0.5, 0.5), OpenCV at (0, 0)
        Kcv[1, 2] -= 0.5
        if model in _FISHEYE:
            D = np.array([coeffs.get(k, 0.0) for k in ("k1", "k2", "k3", "k4")])
            newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                Kcv, D, (w, h), np.eye(3), balance=0.0
            )
            newK = np.array(newK, np.float64)
            newK[0, 2], newK[1, 2] = (w - 1) / 2.0, (h - 1) / 2.0
            mx, my = cv2.fisheye.initUndistortRectifyMap(Kcv, D, np.eye(3), newK, (w, h), cv2.CV_32FC1)
        else:
            D = np.array([coeffs.get(k, 0.0) for k in _CV_ORDER])
            newK, _ = cv2.getOptimalNewCameraMatrix(Kcv, D, (w, h), 0.0, (w, h), centerPrincipalPoint=True)
            newK = np.array(newK, np.float64)
            mx, my = cv2.initUndistortRectifyMap(Kcv, D, None, newK, (w, h), cv2.CV_32FC1)
        newK[0, 2] += 0.5
        newK[1, 2] += 0.5
        return newK, mx, my


# ------------------------------------------------------------------------------------------ split
def _split(root: Path, names: list[str], test_every: int) -> tuple[np.ndarray, np.ndarray]:
    """Train/test indices: ``split.json`` ({"train": [names], "test": [names]}) when the capture has one,
    else every ``test_every``-th view (0, k, 2k, ...) held out, as gsplat's parsers do."""
    c = len(names)
    split_file = root / "split.json"
    if split_file.is_file():
        try:
            split = json.loads(split_file.read_text())
            test_names = set(split["test"])
            train_names = set(split["train"])
        except (ValueError, KeyError, TypeError) as e:
            raise SceneFormatError(split_file, f"expected {{'train': [...], 'test': [...]}} ({e})") from None
        train = np.array([i for i, n in enumerate(names) if n in train_names], np.int64)
        test = np.array([i for i, n in enumerate(names) if n in test_names], np.int64)
    elif test_every > 0:
        idx = np.arange(c)
        test, train = idx[idx % test_every == 0], idx[idx % test_every != 0]
    else:
        train, test = np.arange(c), np.zeros(0, np.int64)
    if len(train) == 0:
        raise SceneFormatError(root, f"no training views left ({c} cameras, {len(test)} held out)")
    return train, test
