"""instant-ngp / nerfstudio ``transforms.json`` cameras, read and written.

* ``transform_matrix`` is an OpenGL camera-to-world matrix (x right, y up, z back); it is converted to
  our OpenCV world-to-camera with :meth:`Cameras.from_opengl_c2w`.
* The world is kept exactly as the file has it. instant-ngp rescales and offsets it on load
  (``scale`` 0.33, ``offset`` [0.5, 0.5, 0.5] and an axis cycle), and nerfstudio's ``applied_transform``
  records what ns-process applied to the COLMAP world; neither is applied nor undone here.
* Intrinsics are global keys or per-frame overrides: ``fl_x fl_y cx cy w h``, with ``camera_angle_x``
  (and ``camera_angle_y``) as the fallback for the focal lengths, ``w``/``h`` from the image file when
  absent, and ``cx``/``cy`` defaulting to the image centre. Distortion ``k1 k2 k3 k4 p1 p2`` is kept in
  ``distortion`` with ``model`` from ``camera_model`` (nerfstudio) or OPENCV / OPENCV_FISHEYE
  (instant-ngp's ``is_fisheye``) when coefficients are present, else PINHOLE.
* ``file_path`` may use Windows separators (``images\\0001.jpg``); it is resolved against the json's folder
  (or, with ``images_dir``, taken by file name inside that folder, as nerfstudio does for ``images_N``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from realm._limits import check_rotation, image_size
from realm._util import write_json_atomic
from realm.errors import ConfigError, SceneFormatError
from realm.scene._cameras import Cameras

DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
_OPENCV_LIKE = ("OPENCV", "SIMPLE_RADIAL", "RADIAL", "FULL_OPENCV")


def read_json(path: Path) -> Any:
    """The JSON value in ``path``; :class:`SceneFormatError` if it cannot be read or parsed."""
    from realm._limits import read_json as _read_json

    return _read_json(path)


def _load_json(path: Path) -> dict[str, Any]:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise SceneFormatError(path, "not a transforms.json: no 'frames' list")
    return data


def _image_path(json_dir: Path, file_path: str, images_dir: Path | None) -> Path:
    rel = PurePosixPath(file_path.replace("\\", "/"))
    if images_dir is not None:
        p = images_dir / rel.name
    else:
        p = Path(os.path.normpath(json_dir / Path(*rel.parts))) if rel.parts else json_dir
    if not p.suffix and not p.exists() and p.with_suffix(".png").exists():  # NeRF-synthetic "./train/r_0"
        p = p.with_suffix(".png")
    return p


def _image_size(path: Path, where: Path) -> tuple[int, int]:
    if not path.is_file():
        raise SceneFormatError(where, f"no 'w'/'h' and cannot read the image size of {path}: no such file")
    return image_size(path)


def _angle(path: Path, where: str, key: str, value: Any) -> float:
    """A field of view in radians, strictly between 0 and pi."""
    try:
        a = float(value)
    except (TypeError, ValueError):
        raise SceneFormatError(path, f"{where}: {key} {value!r} is not a number") from None
    if not 0 < a < math.pi:
        raise SceneFormatError(path, f"{where}: {key}={a:g} must lie strictly between 0 and pi radians")
    return a


def read_transforms_json(path: str | Path, *, images_dir: str | Path | None = None) -> tuple[Cameras, dict]:
    """Cameras of ``path`` and the file's top-level keys other than ``frames`` (e.g. ``ply_file_path``)."""
    path = Path(path)
    data = _load_json(path)
    images_dir = Path(images_dir) if images_dir is not None else None
    c2w, intr, dist, paths, names = [], [], [], [], []
    for i, frame in enumerate(data["frames"]):
        where = f"frame {i}"
        if not isinstance(frame, dict) or "transform_matrix" not in frame or "file_path" not in frame:
            raise SceneFormatError(path, f"{where}: needs 'file_path' and 'transform_matrix'")
        try:
            m = np.asarray(frame["transform_matrix"], np.float64)
        except (ValueError, TypeError):
            raise SceneFormatError(path, f"{where}: transform_matrix is not a 4x4 array of numbers") from None
        if m.shape not in ((4, 4), (3, 4)):
            raise SceneFormatError(path, f"{where}: transform_matrix has shape {m.shape}, expected 4x4")
        check_rotation(path, m[:3, :3], where)
        c2w.append(m[:3])
        image = _image_path(path.parent, str(frame["file_path"]), images_dir)

        def get(key: str, frame: dict = frame) -> Any:
            return frame.get(key, data.get(key))

        w, h = get("w"), get("h")
        if w is None or h is None:
            w, h = _image_size(image, path)
        w, h = int(round(float(w))), int(round(float(h)))
        fx, fy = get("fl_x"), get("fl_y")
        if fx is None:
            if get("camera_angle_x") is None:
                raise SceneFormatError(path, f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
            fx = 0.5 * w / math.tan(0.5 * _angle(path, where, "camera_angle_x", get("camera_angle_x")))
        if fy is None:
            ay = get("camera_angle_y")
            fy = (
                0.5 * h / math.tan(0.5 * _angle(path, where, "camera_angle_y", ay))
                if ay is not None and get("fl_x") is None
                else fx
            )
        cx, cy = get("cx"), get("cy")
        intr.append(
            (
                float(fx),
                float(fy),
                w / 2.0 if cx is None else float(cx),
                h / 2.0 if cy is None else float(cy),
                w,
                h,
            )
        )
        coeffs = {k: float(get(k)) for k in DISTORTION_KEYS if get(k) is not None}
        model = get("camera_model")
        if model is None:
            model = ("OPENCV_FISHEYE" if get("is_fisheye") else "OPENCV") if coeffs else "PINHOLE"
        dist.append({"model": str(model), **coeffs})
        paths.append(image)
        names.append(image.name)
    a = np.array(intr, np.float64).reshape(-1, 6)
    cams = Cameras.from_opengl_c2w(
        np.array(c2w).reshape(-1, 3, 4),
        fx=a[:, 0],
        fy=a[:, 1],
        cx=a[:, 2],
        cy=a[:, 3],
        width=a[:, 4],
        height=a[:, 5],
        distortion=dist,
        image_paths=paths,
        names=names,
    )
    return cams, {k: v for k, v in data.items() if k != "frames"}


def read_transforms(path: str | Path, *, images_dir: str | Path | None = None) -> Cameras:
    """Read the cameras of an instant-ngp / nerfstudio ``transforms.json`` (see the module notes)."""
    return read_transforms_json(path, images_dir=images_dir)[0]


def _frame_intrinsics(cameras: Cameras, i: int) -> dict[str, Any]:
    dist = cameras.distortion[i]
    model = dist.get("model", "PINHOLE")
    coeffs = {k: float(v) for k, v in dist.items() if k != "model"}
    other = sorted(k for k, v in coeffs.items() if k not in DISTORTION_KEYS and v != 0)
    if other:
        raise ConfigError(f"camera {cameras.names[i]!r}: transforms.json cannot hold distortion {other}")
    coeffs = {k: v for k, v in coeffs.items() if k in DISTORTION_KEYS}
    if model in _PINHOLE_MODELS and not any(coeffs.values()):
        model = "PINHOLE"
    elif model in _OPENCV_LIKE:
        model = "OPENCV"
    out: dict[str, Any] = {
        "camera_model": model,
        "fl_x": float(cameras.fx[i]),
        "fl_y": float(cameras.fy[i]),
        "cx": float(cameras.cx[i]),
        "cy": float(cameras.cy[i]),
        "w": int(cameras.width[i]),
        "h": int(cameras.height[i]),
    }
    out.update(coeffs)
    return out


def write_transforms(path: str | Path, cameras: Cameras, *, extra: dict[str, Any] | None = None) -> None:
    """Write ``cameras`` as a nerfstudio-style ``transforms.json`` (atomically).

    Intrinsics are written once at the top level when every camera shares them, else per frame.
    ``file_path`` is the image path relative to the json's folder (POSIX separators) when it lies below it,
    else ``images/<name>``. ``extra`` top-level keys (e.g. ``aabb_scale``) are written as given.
    """
    path = Path(path)
    intr = [_frame_intrinsics(cameras, i) for i in range(len(cameras))]
    shared = intr[0] if intr and all(d == intr[0] for d in intr) else None
    c2w = cameras.to_opengl_c2w()
    frames = []
    root = Path(os.path.abspath(path.parent))
    for i in range(len(cameras)):
        image = cameras.image_paths[i]
        rel = None
        if image is not None:
            try:
                rel = Path(os.path.abspath(image)).relative_to(root).as_posix()
            except ValueError:
                rel = None
        frame: dict[str, Any] = {"file_path": rel or f"images/{cameras.names[i]}"}
        if shared is None:
            frame.update(intr[i])
        frame["transform_matrix"] = c2w[i].tolist()
        frames.append(frame)
    out: dict[str, Any] = dict(shared or {})
    out.update(extra or {})
    out["frames"] = frames
    write_json_atomic(path, out)
