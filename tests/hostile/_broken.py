"""A generator of broken scene inputs: each case writes a small, otherwise valid scene folder and then
breaks one file in one way. ``expect`` is a phrase the one-line error must contain, ``culprit`` the name
of the file it must name."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from realm.scene import Cameras, GaussianScene, write_ply
from realm.scene._colmap import write_colmap
from realm.scene._inria import write_inria_cameras
from realm.scene._transforms import write_transforms

N_GAUSSIANS = 30
W, H = 32, 24


def good_scene(n: int = N_GAUSSIANS, seed: int = 0) -> GaussianScene:
    g = torch.Generator().manual_seed(seed)
    return GaussianScene(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g) - 3,
        opacity_logits=torch.randn(n, generator=g),
        sh=torch.randn(n, 1, 3, generator=g),
    )


def good_cameras(c: int = 3) -> Cameras:
    w2c = []
    for i in range(c):
        a = 2 * np.pi * i / c
        m = np.eye(4)
        m[:3, 3] = [0.1 * np.cos(a), 0.1 * np.sin(a), 4.0]
        w2c.append(m)
    return Cameras(
        world_to_cam=np.stack(w2c),
        fx=40.0,
        fy=40.0,
        cx=W / 2,
        cy=H / 2,
        width=W,
        height=H,
        distortion=[{"model": "PINHOLE"} for _ in range(c)],
        names=[f"{i:04d}.png" for i in range(c)],
    )


def write_base(folder: Path, cameras: str = "transforms.json") -> Path:
    """A valid scene folder: point_cloud.ply, cameras in the given format, images/."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / "point_cloud.ply", good_scene())
    cams = good_cameras()
    (folder / "images").mkdir(exist_ok=True)
    for name in cams.names:
        Image.new("RGB", (W, H), (90, 120, 200)).save(folder / "images" / name)
    if cameras == "transforms.json":
        write_transforms(folder / "transforms.json", cams)
    elif cameras == "colmap-bin":
        write_colmap(folder / "sparse" / "0", cams, binary=True)
    elif cameras == "colmap-txt":
        write_colmap(folder / "sparse" / "0", cams, binary=False)
    elif cameras == "cameras.json":
        write_inria_cameras(folder / "cameras.json", cams)
    return folder


@dataclass(frozen=True)
class Case:
    name: str
    cameras: str
    """Format of the base scene's cameras."""
    brk: Callable[[Path], None]
    """Breaks the base folder in place."""
    expect: str
    culprit: str
    """File (or folder) name the message must contain."""


# ------------------------------------------------------------------------------------------------ PLY
_HEAD = "ply\nformat {fmt} 1.0\nelement vertex {n}\n{props}end_header\n"
_GS_PROPS = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
_GS_PROPS += ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def _header(n: int, props: list[tuple[str, str]], fmt: str = "binary_little_endian") -> bytes:
    lines = "".join(f"property {t} {p}\n" for p, t in props)
    return _HEAD.format(fmt=fmt, n=n, props=lines).encode()


def _ply(data: bytes, name: str = "point_cloud.ply") -> Callable[[Path], None]:
    return lambda f: (f / name).write_bytes(data)


def _ascii_ply(rows: list[str], extra: list[tuple[str, str]] = ()) -> bytes:
    props = [(p, "float") for p in _GS_PROPS] + list(extra)
    return _header(len(rows), props, "ascii") + "".join(r + "\n" for r in rows).encode()


def _ply_nan(f: Path) -> None:
    s = good_scene()
    s.means[3, 0] = float("nan")
    s.log_scales[7, 2] = float("inf")
    write_ply(f / "point_cloud.ply", s)


_ONE = " ".join(["0.1"] * len(_GS_PROPS))

PLY_CASES = [
    Case(
        "ply-no-end-header",
        "transforms.json",
        _ply(b"ply\nformat ascii 1.0\nelement vertex 3\n"),
        "end_header",
        "point_cloud.ply",
    ),
    Case(
        "ply-missing-props",
        "transforms.json",
        _ply(_header(2, [("x", "float"), ("y", "float"), ("z", "float")]) + b"\0" * 24),
        "missing properties",
        "point_cloud.ply",
    ),
    Case(
        "ply-truncated",
        "transforms.json",
        _ply(_header(1000, [(p, "float") for p in _GS_PROPS]) + b"\0" * 100),
        "truncated",
        "point_cloud.ply",
    ),
    Case(
        "ply-huge-count",
        "transforms.json",
        _ply(_header(10**15, [(p, "float") for p in _GS_PROPS])),
        "declares",
        "point_cloud.ply",
    ),
    Case(
        "ply-non-ascii-header",
        "transforms.json",
        _ply(b"ply\nformat ascii 1.0\ncomment \xff\xfe\nelement vertex 0\nend_header\n"),
        "not ASCII",
        "point_cloud.ply",
    ),
    Case(
        "ply-ascii-int-overflow",
        "transforms.json",
        _ply(_ascii_ply([_ONE + " 300"], [("label", "uchar")])),
        "does not fit",
        "point_cloud.ply",
    ),
    Case(
        "ply-ascii-garbage",
        "transforms.json",
        _ply(_ascii_ply([" ".join(["abc"] * len(_GS_PROPS))])),
        "malformed ASCII",
        "point_cloud.ply",
    ),
    Case(
        "ply-unknown-type",
        "transforms.json",
        _ply(_header(1, [("x", "float128")])),
        "unknown type",
        "point_cloud.ply",
    ),
    Case(
        "ply-bad-format",
        "transforms.json",
        _ply(_header(1, [("x", "float")], "binary_middle_endian")),
        "unsupported PLY format",
        "point_cloud.ply",
    ),
    Case("ply-not-ply", "transforms.json", _ply(b"hello world\n"), "not a PLY file", "point_cloud.ply"),
    Case("ply-empty-file", "transforms.json", _ply(b""), "not a PLY file", "point_cloud.ply"),
    Case(
        "ply-other-name-broken",
        "transforms.json",
        lambda f: (
            (f / "point_cloud.ply").unlink(),
            (f / "scene.ply").write_bytes(
                _header(1, [("x", "float"), ("y", "float"), ("z", "float"), ("opacity", "float")])
                + b"\0" * 16
            ),
        ),
        "missing properties",
        "scene.ply",
    ),
    Case(
        "ply-list-property",
        "transforms.json",
        _ply(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int x\nend_header\n1 1\n"),
        "missing properties",
        "point_cloud.ply",
    ),
]


# ------------------------------------------------------------------------------------------ transforms
def _tj(edit: Callable[[dict], None] | None = None, raw: bytes | None = None) -> Callable[[Path], None]:
    def brk(f: Path) -> None:
        p = f / "transforms.json"
        if raw is not None:
            p.write_bytes(raw)
            return
        d = json.loads(p.read_text())
        edit(d)
        p.write_text(json.dumps(d))

    return brk


def _set_frame(key, value):
    def edit(d):
        d.pop("fl_x", None) if key == "camera_angle_x" else None
        d.pop("fl_y", None) if key == "camera_angle_x" else None
        for fr in d["frames"]:
            fr[key] = value

    return edit


def _set_top(key, value):
    return lambda d: d.__setitem__(key, value)


def _matrix(m):
    def edit(d):
        d["frames"][0]["transform_matrix"] = m

    return edit


TRANSFORMS_CASES = [
    Case("tj-not-json", "transforms.json", _tj(raw=b"{not json"), "malformed JSON", "transforms.json"),
    Case(
        "tj-deep-nesting",
        "transforms.json",
        _tj(raw=b"[" * 100_000 + b"]" * 100_000),
        "nested deeper",
        "transforms.json",
    ),
    Case(
        "tj-nan-literal",
        "transforms.json",
        _tj(raw=b'{"frames": [], "fl_x": NaN}'),
        "non-standard JSON",
        "transforms.json",
    ),
    Case("tj-not-utf8", "transforms.json", _tj(raw=b'{"frames": ["\xff"]}'), "not UTF-8", "transforms.json"),
    Case("tj-no-frames", "transforms.json", _tj(raw=b"{}"), "no 'frames'", "transforms.json"),
    Case(
        "tj-angle-zero",
        "transforms.json",
        _tj(_set_frame("camera_angle_x", 0)),
        "camera_angle_x",
        "transforms.json",
    ),
    Case(
        "tj-angle-string",
        "transforms.json",
        _tj(_set_frame("camera_angle_x", "wide")),
        "not a number",
        "transforms.json",
    ),
    Case(
        "tj-singular-matrix", "transforms.json", _tj(_matrix([[0.0] * 4] * 4)), "singular", "transforms.json"
    ),
    Case(
        "tj-ragged-matrix",
        "transforms.json",
        _tj(_matrix([[1, 0], [0, 1, 0]])),
        "transform_matrix",
        "transforms.json",
    ),
    Case(
        "tj-inf-matrix",
        "transforms.json",
        _tj(
            raw=b'{"fl_x": 40, "w": 32, "h": 24, "frames": [{"file_path": "images/0000.png", "transform_matrix": [[1e400,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}'
        ),
        "non-finite",
        "transforms.json",
    ),
    Case("tj-string-focal", "transforms.json", _tj(_set_top("fl_x", "long")), "malformed", "transforms.json"),
    Case(
        "tj-negative-focal",
        "transforms.json",
        _tj(_set_top("fl_x", -5.0)),
        "focal lengths",
        "transforms.json",
    ),
    Case(
        "tj-huge-camera",
        "transforms.json",
        _tj(lambda d: d.update(w=200000, h=200000)),
        "outside 1..",
        "transforms.json",
    ),
    Case(
        "tj-frame-not-object",
        "transforms.json",
        _tj(lambda d: d["frames"].append(7)),
        "needs 'file_path'",
        "transforms.json",
    ),
]


# ------------------------------------------------------------------------------------------------ COLMAP
def _colmap_file(name: str, edit: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def brk(f: Path) -> None:
        p = f / "sparse" / "0" / name
        p.write_bytes(edit(p.read_bytes()))

    return brk


def _bin_camera(model_id: int = 1, width: int = W, height: int = H) -> bytes:
    return (
        struct.pack("<Q", 1)
        + struct.pack("<iiQQ", 1, model_id, width, height)
        + struct.pack("<4d", 40, 40, 16, 12)
    )


def _bin_image(name: bytes, qvec=(1.0, 0, 0, 0)) -> bytes:
    return (
        struct.pack("<Q", 1)
        + struct.pack("<I7dI", 1, *qvec, 0, 0, 4, 1)
        + name
        + b"\0"
        + struct.pack("<Q", 0)
    )


def _txt_line(name: str, words: str) -> Callable[[Path], None]:
    return lambda f: (f / "sparse" / "0" / name).write_text(words + "\n")


COLMAP_CASES = [
    Case(
        "cb-huge-camera",
        "colmap-bin",
        _colmap_file("cameras.bin", lambda b: _bin_camera(width=200000, height=200000)),
        "outside 1..",
        "0",
    ),
    Case(
        "cb-truncated-cameras",
        "colmap-bin",
        _colmap_file("cameras.bin", lambda b: b[:20]),
        "truncated",
        "cameras.bin",
    ),
    Case(
        "cb-huge-camera-count",
        "colmap-bin",
        _colmap_file("cameras.bin", lambda b: struct.pack("<Q", 2**60) + b[8:]),
        "declares",
        "cameras.bin",
    ),
    Case(
        "cb-unknown-model",
        "colmap-bin",
        _colmap_file("cameras.bin", lambda b: _bin_camera(model_id=99)),
        "unknown COLMAP camera model",
        "cameras.bin",
    ),
    Case(
        "cb-non-utf8-name",
        "colmap-bin",
        _colmap_file("images.bin", lambda b: _bin_image(b"\xff\xfe.png")),
        "not UTF-8",
        "images.bin",
    ),
    Case(
        "cb-zero-quaternion",
        "colmap-bin",
        _colmap_file("images.bin", lambda b: _bin_image(b"0000.png", (0, 0, 0, 0))),
        "pose holds non-finite",
        "0",
    ),
    Case(
        "cb-huge-point-count",
        "colmap-bin",
        _colmap_file("points3D.bin", lambda b: struct.pack("<Q", 2**40)),
        "declares",
        "points3D.bin",
    ),
    Case(
        "ct-non-integer-id",
        "colmap-txt",
        _txt_line("cameras.txt", "one PINHOLE 32 24 40 40 16 12"),
        "not an integer",
        "cameras.txt",
    ),
    Case(
        "ct-bad-float",
        "colmap-txt",
        _txt_line("cameras.txt", "1 PINHOLE 32 24 forty 40 16 12"),
        "line 1",
        "cameras.txt",
    ),
    Case(
        "ct-non-utf8",
        "colmap-txt",
        lambda f: (f / "sparse" / "0" / "images.txt").write_bytes(b"1 1 0 0 0 0 0 4 1 \xff.png\n\n"),
        "not UTF-8",
        "images.txt",
    ),
    Case(
        "ct-bad-colour",
        "colmap-txt",
        _txt_line("points3D.txt", "1 0 0 0 300 0 0 0.5"),
        "outside 0..255",
        "points3D.txt",
    ),
    Case(
        "ct-non-integer-image-id",
        "colmap-txt",
        lambda f: (f / "sparse" / "0" / "images.txt").write_text("x 1 0 0 0 0 0 4 1 0000.png\n\n"),
        "not an integer",
        "images.txt",
    ),
]


# ------------------------------------------------------------------------------------------ cameras.json
def _cj(edit: Callable[[list], None]) -> Callable[[Path], None]:
    def brk(f: Path) -> None:
        p = f / "cameras.json"
        d = json.loads(p.read_text())
        edit(d)
        p.write_text(json.dumps(d))

    return brk


INRIA_CASES = [
    Case(
        "cj-not-a-list",
        "cameras.json",
        lambda f: (f / "cameras.json").write_text('{"a": 1}'),
        "expected a list",
        "cameras.json",
    ),
    Case(
        "cj-missing-keys",
        "cameras.json",
        _cj(lambda d: d[0].pop("rotation")),
        "missing rotation",
        "cameras.json",
    ),
    Case(
        "cj-ragged-rotation",
        "cameras.json",
        _cj(lambda d: d[0].__setitem__("rotation", [[1, 0], [0, 1, 0]])),
        "malformed",
        "cameras.json",
    ),
    Case(
        "cj-singular-rotation",
        "cameras.json",
        _cj(lambda d: d[0].__setitem__("rotation", [[0] * 3] * 3)),
        "singular",
        "cameras.json",
    ),
    Case(
        "cj-zero-focal",
        "cameras.json",
        _cj(lambda d: d[0].__setitem__("fx", 0)),
        "focal lengths",
        "cameras.json",
    ),
    Case(
        "cj-string-width",
        "cameras.json",
        _cj(lambda d: d[0].__setitem__("width", "wide")),
        "malformed",
        "cameras.json",
    ),
]


# ------------------------------------------------------------------------------------------------ images
def png_declaring(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width`` x ``height`` (its one data chunk is tiny)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 16))
        + chunk(b"IEND", b"")
    )


def _image(data: bytes) -> Callable[[Path], None]:
    return lambda f: (f / "images" / "0000.png").write_bytes(data)


IMAGE_CASES = [
    Case(
        "img-decompression-bomb",
        "transforms.json",
        _image(png_declaring(60000, 60000)),
        "larger than",
        "0000.png",
    ),
    Case("img-garbage", "transforms.json", _image(b"not an image at all"), "cannot read image", "0000.png"),
]

SCENE_CASES = PLY_CASES + TRANSFORMS_CASES + COLMAP_CASES + INRIA_CASES + IMAGE_CASES


def build_case(case: Case, folder: Path) -> Path:
    write_base(folder, case.cameras)
    case.brk(folder)
    return folder


# ------------------------------------------------------------------------------------- accepted inputs
ACCEPTED = {
    "ply-nan-and-inf-rows": (_ply_nan, "dropped 2 Gaussians"),
    "ply-zero-gaussians": (lambda f: write_ply(f / "point_cloud.ply", good_scene(0)), None),
}


# ------------------------------------------------------------------------------------ masks / features
def npy_declaring(shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """A .npy file whose header declares ``shape`` but holds only 16 bytes of data."""
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 16


def object_npy(path: Path) -> None:
    np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)


ARRAY_CASES = {
    "npy-object": (object_npy, "object arrays"),
    "npy-huge-header": (lambda p: p.write_bytes(npy_declaring((10**12,))), "declares"),
    "npy-garbage": (lambda p: p.write_bytes(b"garbage, not numpy"), "not a readable .npy"),
    "npy-truncated": (lambda p: p.write_bytes(npy_declaring((1000,))), "truncated"),
}
