"""A contact sheet of a written scene: RGB views above their colourised ground-truth id maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from realm._util import atomic_path
from realm.errors import SceneFormatError
from realm.sim._gt import load_ground_truth


def contact_sheet(
    root: str | Path, *, views: list[str] | None = None, count: int = 6, columns: int = 3
) -> np.ndarray:
    """(H, W, 3) uint8 sheet of ``views`` (image names; default ``count`` train views spread evenly
    over the capture), each as RGB on top of its id map, ``columns`` per row, names written in."""
    from realm.render import colorize_ids

    root = Path(root)
    gt = load_ground_truth(root)
    if views is None:
        train = gt.split["train"]
        views = [train[int(i)] for i in np.linspace(0, len(train) - 1, min(count, len(train))).round()]
    tiles = []
    for name in views:
        path = root / "images" / name
        if not path.is_file():
            raise SceneFormatError(path, "no such image")
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
        ids = colorize_ids(gt.id_map(name).astype(np.int64), background=0)
        tile = Image.fromarray(np.concatenate([rgb, ids], 0))
        ImageDraw.Draw(tile).text((3, 2), Path(name).stem, fill=(255, 255, 255))
        tiles.append(np.asarray(tile))
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h + (rows - 1) * 2, columns * w + (columns - 1) * 2, 3), np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * (h + 2) : r * (h + 2) + h, c * (w + 2) : c * (w + 2) + w] = t
    return sheet


def write_contact_sheet(root: str | Path, out: str | Path, **kwargs) -> Path:
    """Write :func:`contact_sheet` of ``root`` to the PNG ``out`` (atomically)."""
    out = Path(out)
    with atomic_path(out) as tmp:
        Image.fromarray(contact_sheet(root, **kwargs)).save(tmp, format="PNG")
    return out
