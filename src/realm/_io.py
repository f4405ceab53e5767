"""Image files in one place: PNG writes (atomic), PNG / id-map reads, the nearest resize of masks and
id maps, and the file stem of a view name."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from realm._util import atomic_path
from realm.errors import SceneFormatError


def png_bytes(image: np.ndarray, *, optimize: bool = False) -> bytes:
    """PNG bytes of a uint8 (H, W, 3) / (H, W) or uint16 (H, W) array (deterministic bytes)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", optimize=optimize)
    return buf.getvalue()


def write_png(path: str | Path, image: np.ndarray, *, optimize: bool = False) -> None:
    """Write ``image`` (see :func:`png_bytes`) as a PNG at ``path``, atomically (parents created)."""
    data = png_bytes(image, optimize=optimize)
    with atomic_path(path, suffix=".png") as tmp:
        tmp.write_bytes(data)


def read_png(path: str | Path) -> np.ndarray:
    """The pixels of the PNG (or other PIL-readable image) at ``path``, as stored; size-checked
    before decoding (``realm._limits``); :class:`SceneFormatError` when it is missing, too large or
    unreadable."""
    from realm._limits import read_image

    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(path, "no such image")
    return read_image(path)


def read_id_map(path: str | Path) -> np.ndarray:
    """(H, W) int32 ids of an id-map or mask PNG (RGB(A) grey images: their first channel)."""
    a = read_png(path)
    if a.ndim == 3:
        a = a[..., 0]
    return a.astype(np.int32)


def resize_nearest(a: np.ndarray, *, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of a (H, W, ...) array to (height, width, ...), pixel centres aligned.

    (``realm.eval``'s metrics resize with PIL's nearest filter instead, as the LERF-Mask protocol does;
    the two differ by a pixel row or column at some sizes.)
    """
    if a.shape[:2] == (height, width):
        return a
    ys = np.minimum((np.arange(height) + 0.5) * a.shape[0] / height, a.shape[0] - 1).astype(np.int64)
    xs = np.minimum((np.arange(width) + 0.5) * a.shape[1] / width, a.shape[1] - 1).astype(np.int64)
    return a[ys][:, xs]


def view_stem(name: str) -> str:
    """The file stem of a view (image) name: 'images\\\\frame_00001.png' -> 'frame_00001'."""
    return Path(str(name).replace("\\", "/")).stem
