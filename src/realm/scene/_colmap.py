"""COLMAP sparse models (``cameras``, ``images``, ``points3D``), binary and text, read and written.

COLMAP's camera frame is already OpenCV's (x right, y down, z forward), and an image's pose
``(qvec (w, x, y, z), tvec)`` maps world points into the camera: ``X_cam = R(q) X_world + t``.

Reading returns a :class:`ColmapModel` that keeps everything the files hold (shared camera ids,
2D keypoints, point tracks) in file order, so that writing it back reproduces the binary files byte for
byte; :meth:`ColmapModel.to_cameras` converts it into our per-image :class:`Cameras`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from realm._limits import check_count
from realm._util import atomic_path, write_bytes_atomic
from realm.errors import ConfigError, SceneFormatError
from realm.scene._cameras import Cameras
from realm.scene._points import PointCloud

# COLMAP model id -> (name, parameter names). Single-focal models use "f"; distortion names follow
# COLMAP's documentation except SIMPLE_RADIAL's "k", stored as "k1" (it is the k1 of RADIAL).
CAMERA_MODELS: dict[int, tuple[str, tuple[str, ...]]] = {
    0: ("SIMPLE_PINHOLE", ("f", "cx", "cy")),
    1: ("PINHOLE", ("fx", "fy", "cx", "cy")),
    2: ("SIMPLE_RADIAL", ("f", "cx", "cy", "k1")),
    3: ("RADIAL", ("f", "cx", "cy", "k1", "k2")),
    4: ("OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    5: ("OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    6: ("FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    7: ("FOV", ("fx", "fy", "cx", "cy", "omega")),
    8: ("SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k1")),
    9: ("RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2")),
    10: ("THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    11: (
        "RAD_TAN_THIN_PRISM_FISHEYE",
        ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
    ),
}
MODEL_IDS: dict[str, int] = {name: mid for mid, (name, _) in CAMERA_MODELS.items()}
_INTRINSIC_NAMES = ("f", "fx", "fy", "cx", "cy")

_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3d_id", "<i8")])
_POINT3D_HEAD = np.dtype(
    [("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"), ("track_length", "<u8")]
)
_TRACK = np.dtype([("image_id", "<i4"), ("point2d_idx", "<i4")])


@dataclass
class ColmapCamera:
    """One COLMAP camera (intrinsics shared by the images that reference its id)."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray
    """(P,) float64 parameters in COLMAP's order for ``model``."""

    def param_dict(self) -> dict[str, float]:
        names = CAMERA_MODELS[MODEL_IDS[self.model]][1]
        return {n: float(v) for n, v in zip(names, self.params, strict=True)}


@dataclass
class ColmapImage:
    """One registered image: its pose, camera id, file name and 2D keypoints."""

    id: int
    qvec: np.ndarray
    """(4,) float64 world-to-camera rotation quaternion (w, x, y, z)."""
    tvec: np.ndarray
    """(3,) float64 world-to-camera translation."""
    camera_id: int
    name: str
    """File name relative to the images folder (may hold sub-folders, always '/')."""
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(M, 2) float64 keypoint positions in pixels."""
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(M,) int64 id of the 3D point each keypoint observes, -1 for none."""

    def world_to_cam(self) -> np.ndarray:
        """(4, 4) OpenCV world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = qvec_to_rotmat(self.qvec)
        m[:3, 3] = self.tvec
        return m


@dataclass
class ColmapModel:
    """A COLMAP sparse reconstruction, in file order."""

    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]
    points: PointCloud
    path: Path | None = None
    """Folder the model was read from, if any."""

    def to_cameras(self, images_dir: str | Path | None = None, *, sort_by_name: bool = True) -> Cameras:
        """Our per-image :class:`Cameras`.

        Args:
            images_dir: folder the image names are relative to; ``image_paths`` are ``images_dir / name``
                (None: ``image_paths`` are None).
            sort_by_name: order the cameras by image name (as the INRIA and gsplat loaders do); else keep
                file order.
        """
        images = sorted(self.images, key=lambda im: im.name) if sort_by_name else list(self.images)
        where = self.path if self.path is not None else "<COLMAP model>"
        for im in images:
            if im.camera_id not in self.cameras:
                raise SceneFormatError(
                    where, f"image {im.id} {im.name!r} references unknown camera {im.camera_id}"
                )
        cams = [self.cameras[im.camera_id] for im in images]
        intr = [_intrinsics(c) for c in cams]
        return Cameras(
            world_to_cam=np.stack([im.world_to_cam() for im in images]) if images else np.zeros((0, 4, 4)),
            fx=[i[0] for i in intr],
            fy=[i[1] for i in intr],
            cx=[i[2] for i in intr],
            cy=[i[3] for i in intr],
            width=[c.width for c in cams],
            height=[c.height for c in cams],
            distortion=[_distortion(c) for c in cams],
            image_paths=[Path(images_dir) / im.name if images_dir is not None else None for im in images],
            names=[im.name for im in images],
        )

    @staticmethod
    def from_cameras(cameras: Cameras, points: PointCloud | None = None) -> ColmapModel:
        """A model of ``cameras`` (one image each, named ``cameras.names``) and optional ``points``.

        Cameras with identical intrinsics share one COLMAP camera. The COLMAP camera model is the one in
        ``distortion["model"]`` when it is a COLMAP model, else OPENCV / OPENCV_FISHEYE when there are
        distortion coefficients, else PINHOLE; missing coefficients are 0.
        """
        shared: dict[tuple, int] = {}
        colmap_cams: dict[int, ColmapCamera] = {}
        images = []
        for i in range(len(cameras)):
            model, params = _colmap_params(cameras, i)
            key = (model, int(cameras.width[i]), int(cameras.height[i]), params)
            if key not in shared:
                cid = len(shared) + 1
                shared[key] = cid
                colmap_cams[cid] = ColmapCamera(cid, model, key[1], key[2], np.array(params, np.float64))
            w2c = cameras.world_to_cam[i]
            images.append(
                ColmapImage(
                    id=i + 1,
                    qvec=rotmat_to_qvec(w2c[:3, :3]),
                    tvec=w2c[:3, 3].copy(),
                    camera_id=shared[key],
                    name=cameras.names[i],
                )
            )
        points = points if points is not None else PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
        return ColmapModel(cameras=colmap_cams, images=images, points=points)


# ------------------------------------------------------------------------------------------- rotations
def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) -> (3, 3) rotation matrix (the quaternion is normalised first)."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion -> NaN, refused by the loader
        w, x, y, z = np.asarray(qvec, np.float64) / np.linalg.norm(qvec)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q) / np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ------------------------------------------------------------------------------------------- intrinsics
def _intrinsics(cam: ColmapCamera) -> tuple[float, float, float, float]:
    p = cam.param_dict()
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    return fx, fy, p["cx"], p["cy"]


def _distortion(cam: ColmapCamera) -> dict[str, Any]:
    return {"model": cam.model, **{k: v for k, v in cam.param_dict().items() if k not in _INTRINSIC_NAMES}}


def _colmap_params(cameras: Cameras, i: int) -> tuple[str, tuple[float, ...]]:
    dist = cameras.distortion[i]
    coeffs = {k: float(v) for k, v in dist.items() if k != "model"}
    model = dist.get("model")
    if model not in MODEL_IDS:
        if model not in (None, "PINHOLE", "OPENCV", "OPENCV_FISHEYE") and any(coeffs.values()):
            raise ConfigError(
                f"camera {cameras.names[i]!r}: distortion model {model!r} has no COLMAP equivalent"
            )
        if not any(coeffs.values()):
            model = "PINHOLE"
        elif model == "OPENCV_FISHEYE" or ({"k3", "k4"} & set(coeffs) and not {"p1", "p2"} & set(coeffs)):
            model = "OPENCV_FISHEYE"
        else:
            model = "OPENCV"
    fx, fy = float(cameras.fx[i]), float(cameras.fy[i])
    if CAMERA_MODELS[MODEL_IDS[model]][1][0] == "f" and fx != fy:
        if any(coeffs.values()):
            raise ConfigError(f"camera {cameras.names[i]!r}: {model} needs fx == fy, got {fx} and {fy}")
        model = "PINHOLE"
    values = {"f": fx, "fx": fx, "fy": fy, "cx": float(cameras.cx[i]), "cy": float(cameras.cy[i]), **coeffs}
    extra = set(coeffs) - set(CAMERA_MODELS[MODEL_IDS[model]][1])
    if any(coeffs[k] for k in extra):
        raise ConfigError(f"camera {cameras.names[i]!r}: {model} cannot hold distortion {sorted(extra)}")
    return model, tuple(values.get(n, 0.0) for n in CAMERA_MODELS[MODEL_IDS[model]][1])


# ------------------------------------------------------------------------------------------- reading
class _Bytes:
    """Sequential little-endian reads from a file's bytes with a clear error when they run out."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise SceneFormatError(path, f"cannot read COLMAP file: {e.strerror or e}") from e
        self.pos = 0

    def need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.data):
            raise SceneFormatError(
                self.path, f"truncated: {what} needs {n} B at offset {self.pos}, file has {len(self.data)} B"
            )

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        self.need(size, what)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        self.need(dtype.itemsize * count, what)
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos).copy()
        self.pos += dtype.itemsize * count
        return out

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise SceneFormatError(self.path, f"truncated: {what} has no terminating NUL")
        try:
            s = self.data[self.pos : end].decode("utf-8")
        except UnicodeDecodeError:
            raise SceneFormatError(self.path, f"{what} is not UTF-8 text (offset {self.pos})") from None
        self.pos = end + 1
        return s


def _model_by_id(path: Path, cam_id: int, model_id: int) -> tuple[str, tuple[str, ...]]:
    if model_id not in CAMERA_MODELS:
        raise SceneFormatError(path, f"camera {cam_id}: unknown COLMAP camera model id {model_id}")
    return CAMERA_MODELS[model_id]


def read_cameras_binary(path: str | Path) -> dict[int, ColmapCamera]:
    path = Path(path)
    r = _Bytes(path)
    (n,) = r.unpack("<Q", "camera count")
    check_count(path, n, "cameras", bytes_each=struct.calcsize("<iiQQ"), available=len(r.data) - r.pos)
    cams = {}
    for i in range(n):
        cid, mid, w, h = r.unpack("<iiQQ", f"camera {i}")
        name, pnames = _model_by_id(path, cid, mid)
        cams[cid] = ColmapCamera(
            cid, name, w, h, r.array(np.dtype("<f8"), len(pnames), f"camera {cid} params")
        )
    return cams


def read_images_binary(path: str | Path) -> list[ColmapImage]:
    path = Path(path)
    r = _Bytes(path)
    (n,) = r.unpack("<Q", "image count")
    check_count(path, n, "images", bytes_each=struct.calcsize("<I7dI"), available=len(r.data) - r.pos)
    images = []
    for i in range(n):
        iid, *pose, cid = r.unpack("<I7dI", f"image {i}")
        name = r.cstring(f"image {iid} name")
        (m,) = r.unpack("<Q", f"image {iid} keypoint count")
        pts = r.array(_POINT2D, m, f"image {iid} keypoints")
        xys = np.stack([pts["x"], pts["y"]], axis=1)
        images.append(
            ColmapImage(iid, np.array(pose[:4]), np.array(pose[4:]), cid, name, xys, pts["point3d_id"])
        )
    return images


def read_points3d_binary(path: str | Path) -> PointCloud:
    path = Path(path)
    r = _Bytes(path)
    (n,) = r.unpack("<Q", "point count")
    data, base, head = r.data, r.pos, _POINT3D_HEAD.itemsize
    check_count(path, n, "points", bytes_each=head, available=len(data) - base)
    offsets = np.empty(n, np.int64)
    lengths = np.empty(n, np.int64)
    pos = base
    for i in range(n):  # records have variable length: find where each one starts
        if pos + head > len(data):
            raise SceneFormatError(
                path, f"truncated: point {i} needs {head} B at offset {pos}, file has {len(data)} B"
            )
        offsets[i] = pos
        (lengths[i],) = struct.unpack_from("<Q", data, pos + head - 8)
        pos += head + 8 * int(lengths[i])
    if pos > len(data):
        raise SceneFormatError(
            path, f"truncated: the last point track ends at {pos} B, file has {len(data)} B"
        )
    buf = np.frombuffer(data, np.uint8)
    heads = buf[offsets[:, None] + np.arange(head)].copy().view(_POINT3D_HEAD).reshape(n)
    track_offsets = np.concatenate([[0], np.cumsum(lengths)])
    starts = np.repeat(offsets + head, lengths) + 8 * (
        np.arange(track_offsets[-1]) - np.repeat(track_offsets[:-1], lengths)
    )
    tracks = buf[starts[:, None] + np.arange(8)].copy().view(_TRACK).reshape(-1)
    return PointCloud(
        xyz=heads["xyz"],
        rgb=heads["rgb"],
        error=heads["error"],
        ids=heads["id"].astype(np.int64),
        track_offsets=track_offsets,
        track_image_ids=tracks["image_id"],
        track_point2d_idx=tracks["point2d_idx"],
    )


def _data_lines(path: Path) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneFormatError(path, f"cannot read COLMAP file: {e.strerror or e}") from e
    except UnicodeDecodeError as e:
        raise SceneFormatError(path, f"not UTF-8 text (byte {e.start})") from None
    return text.splitlines()


def _parse_ints(path: Path, words: list[str], lineno: int, what: str = "integer") -> list[int]:
    try:
        return [int(w) for w in words]
    except ValueError:
        bad = next(w for w in words if not w.lstrip("+-").isdigit())
        raise SceneFormatError(path, f"line {lineno}: {bad[:40]!r} is not an {what}") from None


def _parse_floats(path: Path, words: list[str], lineno: int) -> np.ndarray:
    try:
        return np.array([float(w) for w in words], np.float64)
    except ValueError as e:
        raise SceneFormatError(path, f"line {lineno}: {e}") from e


def read_cameras_text(path: str | Path) -> dict[int, ColmapCamera]:
    path = Path(path)
    cams = {}
    for lineno, line in enumerate(_data_lines(path), 1):
        w = line.split()
        if not w or w[0].startswith("#"):
            continue
        if len(w) < 4:
            raise SceneFormatError(path, f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        if w[1] not in MODEL_IDS:
            raise SceneFormatError(path, f"camera {w[0]}: unknown COLMAP camera model {w[1]!r}")
        pnames = CAMERA_MODELS[MODEL_IDS[w[1]]][1]
        if len(w) != 4 + len(pnames):
            raise SceneFormatError(
                path, f"line {lineno}: {w[1]} needs {len(pnames)} params, got {len(w) - 4}"
            )
        cid, width, height = _parse_ints(path, [w[0], w[2], w[3]], lineno)
        cams[cid] = ColmapCamera(cid, w[1], width, height, _parse_floats(path, w[4:], lineno))
    return cams


def read_images_text(path: str | Path) -> list[ColmapImage]:
    path = Path(path)
    lines = _data_lines(path)
    images = []
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        w = line.split(None, 9)
        if len(w) != 10:
            raise SceneFormatError(path, f"line {i}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        pose = _parse_floats(path, w[1:8], i)
        pts = lines[i].split() if i < len(lines) else []
        i += 1
        if len(pts) % 3:
            raise SceneFormatError(path, f"line {i}: POINTS2D must be (X, Y, POINT3D_ID) triples")
        try:
            xys = np.array([pts[0::3], pts[1::3]], np.float64).T.reshape(-1, 2)
            ids = np.array(pts[2::3], np.int64).reshape(-1)
        except ValueError as e:
            raise SceneFormatError(path, f"line {i}: {e}") from e
        iid, cid = _parse_ints(path, [w[0], w[8]], i - 1)
        images.append(ColmapImage(iid, pose[:4], pose[4:], cid, w[9].rstrip("\r\n"), xys, ids))
    return images


def read_points3d_text(path: str | Path) -> PointCloud:
    path = Path(path)
    ids, xyz, rgb, err, lengths, tracks = [], [], [], [], [], []
    for lineno, line in enumerate(_data_lines(path), 1):
        w = line.split()
        if not w or w[0].startswith("#"):
            continue
        if len(w) < 8 or (len(w) - 8) % 2:
            raise SceneFormatError(path, f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[]")
        ids.append(_parse_ints(path, w[:1], lineno)[0])
        xyz.append(_parse_floats(path, w[1:4], lineno))
        rgb.append(_parse_ints(path, w[4:7], lineno))
        if not all(0 <= v <= 255 for v in rgb[-1]):
            raise SceneFormatError(path, f"line {lineno}: colour {rgb[-1]} is outside 0..255")
        err.append(float(_parse_floats(path, w[7:8], lineno)[0]))
        lengths.append((len(w) - 8) // 2)
        tracks.extend(_parse_ints(path, w[8:], lineno))
    t = np.array(tracks, np.int32).reshape(-1, 2)
    return PointCloud(
        xyz=np.array(xyz).reshape(-1, 3),
        rgb=np.array(rgb, np.uint8).reshape(-1, 3),
        error=np.array(err),
        ids=np.array(ids, np.int64),
        track_offsets=np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]),
        track_image_ids=t[:, 0],
        track_point2d_idx=t[:, 1],
    )


def colmap_model_kind(folder: str | Path) -> str | None:
    """``"binary"``, ``"text"`` or None: which COLMAP model ``folder`` holds (by ``cameras.bin``/``.txt``)."""
    folder = Path(folder)
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        return "binary"
    if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        return "text"
    return None


def read_colmap(path: str | Path) -> ColmapModel:
    """Read the COLMAP model in folder ``path`` (binary preferred over text when both exist).

    ``points3D`` may be absent (then the model has no points). Raises :class:`SceneFormatError` for a
    missing, truncated or malformed file, an unknown camera model, or an image whose camera is unknown.
    """
    path = Path(path)
    kind = colmap_model_kind(path)
    if kind is None:
        raise SceneFormatError(
            path, "no COLMAP model here (needs cameras.bin + images.bin or cameras.txt + images.txt)"
        )
    ext = ".bin" if kind == "binary" else ".txt"
    readers = (
        (read_cameras_binary, read_images_binary, read_points3d_binary)
        if kind == "binary"
        else (read_cameras_text, read_images_text, read_points3d_text)
    )
    cameras = readers[0](path / f"cameras{ext}")
    images = readers[1](path / f"images{ext}")
    for im in images:
        if im.camera_id not in cameras:
            raise SceneFormatError(
                path / f"images{ext}", f"image {im.id} {im.name!r} references unknown camera {im.camera_id}"
            )
    pts_path = path / f"points3D{ext}"
    points = (
        readers[2](pts_path)
        if pts_path.is_file()
        else PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    )
    return ColmapModel(cameras=cameras, images=images, points=points, path=path)


# ------------------------------------------------------------------------------------------- writing
def cameras_binary_bytes(cameras: dict[int, ColmapCamera]) -> bytes:
    out = [struct.pack("<Q", len(cameras))]
    for c in cameras.values():
        out.append(struct.pack("<iiQQ", c.id, MODEL_IDS[c.model], c.width, c.height))
        out.append(np.asarray(c.params, "<f8").tobytes())
    return b"".join(out)


def images_binary_bytes(images: list[ColmapImage]) -> bytes:
    out = [struct.pack("<Q", len(images))]
    for im in images:
        out.append(struct.pack("<I7dI", im.id, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        pts = np.empty(len(im.point3d_ids), _POINT2D)
        pts["x"], pts["y"], pts["point3d_id"] = im.xys[:, 0], im.xys[:, 1], im.point3d_ids
        out.append(struct.pack("<Q", len(pts)) + pts.tobytes())
    return b"".join(out)


def points3d_binary_bytes(points: PointCloud) -> bytes:
    n, head = len(points), _POINT3D_HEAD.itemsize
    lengths = points.track_lengths
    heads = np.empty(n, _POINT3D_HEAD)
    heads["id"], heads["xyz"], heads["rgb"] = points.ids, points.xyz, points.rgb
    heads["error"], heads["track_length"] = points.error, lengths
    tracks = np.empty(len(points.track_image_ids), _TRACK)
    tracks["image_id"], tracks["point2d_idx"] = points.track_image_ids, points.track_point2d_idx
    sizes = head + 8 * lengths
    offsets = (8 + np.cumsum(sizes) - sizes).astype(np.int64)
    buf = np.empty(8 + int(sizes.sum()), np.uint8)
    buf[:8] = np.frombuffer(struct.pack("<Q", n), np.uint8)
    buf[offsets[:, None] + np.arange(head)] = heads.view(np.uint8).reshape(n, head)
    t = points.track_offsets
    starts = np.repeat(offsets + head, lengths) + 8 * (np.arange(t[-1]) - np.repeat(t[:-1], lengths))
    buf[starts[:, None] + np.arange(8)] = tracks.view(np.uint8).reshape(-1, 8)
    return buf.tobytes()


def _f(v: float) -> str:
    return repr(float(v))


def cameras_text(cameras: dict[int, ColmapCamera]) -> str:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cameras)}",
    ]
    lines += [
        " ".join([str(c.id), c.model, str(c.width), str(c.height), *map(_f, c.params)])
        for c in cameras.values()
    ]
    return "\n".join(lines) + "\n"


def images_text(images: list[ColmapImage]) -> str:
    mean_obs = sum(int((im.point3d_ids >= 0).sum()) for im in images) / max(1, len(images))
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(images)}, mean observations per image: {mean_obs}",
    ]
    for im in images:
        lines.append(" ".join([str(im.id), *map(_f, im.qvec), *map(_f, im.tvec), str(im.camera_id), im.name]))
        pairs = zip(im.xys.tolist(), im.point3d_ids.tolist(), strict=True)
        lines.append(" ".join(f"{x!r} {y!r} {p}" for (x, y), p in pairs))
    return "\n".join(lines) + "\n"


def points3d_text(points: PointCloud) -> str:
    lengths = points.track_lengths
    mean_track = float(lengths.mean()) if len(points) else 0.0
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}, mean track length: {mean_track}",
    ]
    t = points.track_offsets.tolist()
    flat = np.stack([points.track_image_ids, points.track_point2d_idx], axis=1).reshape(-1).tolist()
    rows = zip(
        points.ids.tolist(), points.xyz.tolist(), points.rgb.tolist(), points.error.tolist(), strict=True
    )
    for i, (pid, (x, y, z), (r, g, b), err) in enumerate(rows):
        track = " ".join(map(str, flat[2 * t[i] : 2 * t[i + 1]]))
        lines.append(f"{pid} {x!r} {y!r} {z!r} {r} {g} {b} {err!r}" + (f" {track}" if track else ""))
    return "\n".join(lines) + "\n"


def write_colmap(
    path: str | Path, model: ColmapModel | Cameras, *, points: PointCloud | None = None, binary: bool = True
) -> None:
    """Write a COLMAP model (``cameras``, ``images``, ``points3D``) into folder ``path``, each file atomically.

    Args:
        path: output folder (created), e.g. ``scene/sparse/0``.
        model: a :class:`ColmapModel`, or :class:`Cameras` (converted with :meth:`ColmapModel.from_cameras`).
        points: with ``Cameras``, the 3D points to write (default none).
        binary: ``.bin`` files (True) or ``.txt`` files.
    """
    if isinstance(model, Cameras):
        model = ColmapModel.from_cameras(model, points)
    elif points is not None:
        raise ConfigError("write_colmap: pass points only together with Cameras (a ColmapModel has its own)")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if binary:
        write_bytes_atomic(path / "cameras.bin", cameras_binary_bytes(model.cameras))
        write_bytes_atomic(path / "images.bin", images_binary_bytes(model.images))
        write_bytes_atomic(path / "points3D.bin", points3d_binary_bytes(model.points))
    else:
        for name, text in (
            ("cameras.txt", cameras_text(model.cameras)),
            ("images.txt", images_text(model.images)),
            ("points3D.txt", points3d_text(model.points)),
        ):
            with atomic_path(path / name) as tmp:
                tmp.write_text(text, encoding="utf-8")
