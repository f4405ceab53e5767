"""Resource limits checked before anything is allocated from a size a data file declares.

Every limit is a module constant (documented in ``docs/RELIABILITY.md``); breaking one raises a
:class:`realm.errors.SceneFormatError` with one line naming the file and the value.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

from realm.errors import SceneFormatError

MAX_CAMERA_SIDE = 16384
"""Largest camera width or height (pixels) a cameras file may declare; renders are sized from it."""
MAX_CAMERA_PIXELS = 100_000_000
"""Largest width x height (pixels) of one camera."""
MAX_IMAGE_PIXELS = 100_000_000
"""Largest image (width x height) read or probed; bigger headers are refused (decompression bombs)."""
MAX_JSON_BYTES = 256 << 20
"""Largest JSON file read (bytes)."""
MAX_ELEMENTS = 1 << 31
"""Largest element count (Gaussians, SfM points, images, array rows) a header may declare."""


def check_count(
    path: str | Path, count: int, what: str, *, bytes_each: int = 0, available: int | None = None
) -> int:
    """``count`` if it is a sane element count for ``path``: 0 <= count <= MAX_ELEMENTS and, when given,
    ``count * bytes_each`` fits the ``available`` bytes of the file."""
    if not 0 <= count <= MAX_ELEMENTS:
        raise SceneFormatError(path, f"declares {count} {what} (limit {MAX_ELEMENTS})")
    if available is not None and count * bytes_each > available:
        raise SceneFormatError(
            path, f"truncated: declares {count} {what} x {bytes_each} B but only {available} B follow"
        )
    return count


def check_camera_size(path: str | Path, width: int, height: int, name: str = "camera") -> None:
    """Refuse a camera size outside 1..MAX_CAMERA_SIDE per side or above MAX_CAMERA_PIXELS."""
    if not (1 <= width <= MAX_CAMERA_SIDE and 1 <= height <= MAX_CAMERA_SIDE):
        raise SceneFormatError(
            path, f"{name}: size {width}x{height} is outside 1..{MAX_CAMERA_SIDE} pixels per side"
        )
    if width * height > MAX_CAMERA_PIXELS:
        raise SceneFormatError(path, f"{name}: {width}x{height} exceeds {MAX_CAMERA_PIXELS} pixels")


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header; :class:`SceneFormatError` when it is unreadable
    or larger than MAX_IMAGE_PIXELS."""
    from PIL import Image

    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
    except Image.DecompressionBombError:
        raise SceneFormatError(path, f"image is larger than {MAX_IMAGE_PIXELS} pixels") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise SceneFormatError(path, f"cannot read image: {e}") from None
    if w * h > MAX_IMAGE_PIXELS:
        raise SceneFormatError(path, f"image is {w}x{h}, larger than {MAX_IMAGE_PIXELS} pixels")
    return w, h


def read_image(path: str | Path, mode: str | None = None) -> np.ndarray:
    """An image file as an array (converted to ``mode`` when given), size-checked before decoding."""
    from PIL import Image

    image_size(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return np.asarray(im.convert(mode) if mode else im)
    except (OSError, ValueError, SyntaxError) as e:
        raise SceneFormatError(path, f"cannot decode image: {e}") from None


def parse_json_bytes(path: str | Path, data: bytes):
    """The JSON value of ``data`` (read from ``path``): standard JSON only (no NaN/Infinity), nesting
    bounded by the interpreter's recursion limit."""
    import json

    def no_constants(word: str):
        raise ValueError(f"non-standard JSON value {word}")

    try:
        return json.loads(data.decode("utf-8"), parse_constant=no_constants)
    except RecursionError:
        raise SceneFormatError(
            path, f"malformed JSON: nested deeper than {sys.getrecursionlimit()} levels"
        ) from None
    except UnicodeDecodeError as e:
        raise SceneFormatError(path, f"malformed JSON: not UTF-8 ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise SceneFormatError(path, f"malformed JSON ({e.msg} at line {e.lineno})") from None
    except ValueError as e:
        raise SceneFormatError(path, f"malformed JSON ({e})") from None


def read_json(path: str | Path):
    """The JSON value in ``path`` (at most MAX_JSON_BYTES; see :func:`parse_json_bytes`)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_JSON_BYTES:
            raise SceneFormatError(path, f"JSON file of {size} B exceeds {MAX_JSON_BYTES} B")
        data = path.read_bytes()
    except OSError as e:
        raise SceneFormatError(path, f"cannot read: {e.strerror or e}") from None
    return parse_json_bytes(path, data)


def load_npy(path: str | Path, *, mmap: bool = False) -> np.ndarray:
    """A ``.npy`` array, its header checked first: no object/void dtypes (no pickle), a shape whose size
    the file actually holds (nothing is allocated from a bigger declared size)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            offset = f.tell()
        size = path.stat().st_size
    except OSError as e:
        raise SceneFormatError(path, f"cannot read: {e.strerror or e}") from None
    except (ValueError, SyntaxError, TypeError) as e:
        raise SceneFormatError(
            path, f"not a readable .npy array file ({' '.join(str(e).split())[:120]})"
        ) from None
    if dtype.hasobject or dtype.kind == "V":
        raise SceneFormatError(path, f"holds {dtype} values (object arrays are refused: no pickle)")
    count = int(np.prod(shape, dtype=object))
    check_count(path, count, "array elements", bytes_each=dtype.itemsize, available=size - offset)
    try:
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (ValueError, OSError) as e:
        raise SceneFormatError(path, f"unreadable .npy ({' '.join(str(e).split())[:120]})") from None


MIN_ROTATION_DET = 1e-6
"""A camera rotation block with |det| below this (or non-finite entries) is refused as singular."""


def check_rotation(path: str | Path, rotation: np.ndarray, name: str) -> None:
    """Refuse a (3, 3) camera rotation (or rotation-and-scale) block that is non-finite or singular."""
    r = np.asarray(rotation, np.float64)
    if not np.isfinite(r).all():
        raise SceneFormatError(path, f"{name}: pose holds non-finite values")
    if abs(float(np.linalg.det(r))) < MIN_ROTATION_DET:
        raise SceneFormatError(path, f"{name}: pose rotation is singular (determinant ~ 0)")


def check_cameras(path: str | Path, cameras) -> None:
    """Refuse cameras with a size outside the limits, non-finite or non-positive focal lengths,
    non-finite principal points, or non-finite or singular poses (``cameras``: a realm Cameras)."""
    for i in range(len(cameras)):
        name = f"camera {cameras.names[i]!r}"
        check_camera_size(path, int(cameras.width[i]), int(cameras.height[i]), name)
        fx, fy, cx, cy = (float(getattr(cameras, k)[i]) for k in ("fx", "fy", "cx", "cy"))
        if not (np.isfinite([fx, fy]).all() and fx > 0 and fy > 0):
            raise SceneFormatError(path, f"{name}: focal lengths fx={fx:g} fy={fy:g} must be finite and > 0")
        if not np.isfinite([cx, cy]).all():
            raise SceneFormatError(path, f"{name}: principal point cx={cx:g} cy={cy:g} is not finite")
        w2c = cameras.world_to_cam[i]
        if not np.isfinite(w2c).all():
            raise SceneFormatError(path, f"{name}: pose holds non-finite values")
        check_rotation(path, w2c[:3, :3], name)
