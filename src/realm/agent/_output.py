"""Writing a query's result: mask, segmented PLY, overlay pictures, result.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from realm._io import write_png
from realm._util import output_set, save_npy_atomic, write_json_atomic
from realm.agent._query import QueryEngine, QueryResult

OVERLAY_COLOR = np.array([255, 40, 40], np.float32)


def overlay(image: np.ndarray, mask: np.ndarray, *, strength: float = 0.55) -> np.ndarray:
    """Tint ``mask`` pixels of an (H, W, 3) uint8 image and draw the mask's outline."""
    from scipy import ndimage

    out = image.astype(np.float32).copy()
    out[mask] = (1 - strength) * out[mask] + strength * OVERLAY_COLOR
    edge = mask & ~ndimage.binary_erosion(mask, iterations=1)
    out[edge] = (255, 255, 0)
    return out.clip(0, 255).astype(np.uint8)


@torch.no_grad()
def result_overlays(
    engine: QueryEngine, result: QueryResult, *, max_views: int = 4
) -> list[tuple[str, np.ndarray]]:
    """Overlay renders of the 3D mask from up to ``max_views`` of the global views."""
    from realm.render import render

    cand = engine.candidate_views()
    names = [n for n in result.global_views][:max_views] or list(cand.cameras.names[:max_views])
    idx = [list(cand.cameras.names).index(n) for n in names if n in cand.cameras.names]
    cams = cand.cameras[idx]
    m = torch.as_tensor(result.mask3d, dtype=torch.float32, device=engine.scene.device)[:, None]
    out = render(engine.scene, cams, features=m, rgb=True, depth="none", backend=engine.backend)
    assert out.colors is not None and out.features is not None
    pics = []
    for j in range(len(cams)):
        rgb = (out.colors[j].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        pics.append((cams.names[j], overlay(rgb, out.features[j, ..., 0].cpu().numpy() > 0.5)))
    return pics


def write_query_outputs(
    engine: QueryEngine, result: QueryResult, out: str | Path, *, extra: dict | None = None
) -> Path:
    """Write ``mask3d.npy``, ``object.ply``, ``overlays.png`` and ``result.json`` as one output set ``out``
    (:func:`realm._util.output_set`: the folder holds this run's files only, or the earlier run's). A
    multi-target result adds ``target_masks.npy`` ((T, N) bool, one row per target); ``mask3d.npy`` and
    ``object.ply`` hold the union. Not found: no PLY, no overlays; ``result.json`` says so."""
    from realm.agent._set_query import SetQueryResult
    from realm.scene import write_ply

    out = Path(out)
    names = ("mask3d.npy", "object.ply", "overlays.png", "result.json", "target_masks.npy")
    with output_set(out, command="realm query", replaces=names) as tmp:  # never an earlier run's files
        save_npy_atomic(tmp / "mask3d.npy", result.mask3d.astype(bool))
        files = {"mask3d": "mask3d.npy"}
        if isinstance(result, SetQueryResult) and result.targets:  # (T, N) bool, in targets' order
            save_npy_atomic(
                tmp / "target_masks.npy", np.stack([t.mask3d.astype(bool) for t in result.targets])
            )
            files["target_masks"] = "target_masks.npy"
        if result.found and result.mask3d.any():
            obj = engine.scene.subset(torch.as_tensor(result.mask3d, device=engine.scene.device)).to("cpu")
            write_ply(tmp / "object.ply", obj)
            files["object_ply"] = "object.ply"
            pics = result_overlays(engine, result)
            if pics:
                grid = np.concatenate([p for _, p in pics], axis=1)
                write_png(tmp / "overlays.png", grid)
                files["overlays"] = "overlays.png"
        doc = result.to_json()
        doc["files"] = files
        if extra:
            doc.update(extra)
        write_json_atomic(tmp / "result.json", doc)
    return out


def draw_box(image: np.ndarray, box_xyxy, text: str = "") -> np.ndarray:
    """Draw an XYXY pixel box (and a caption) on an (H, W, 3) uint8 image."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(image)
    d = ImageDraw.Draw(im)
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    d.rectangle([x0, y0, x1 - 1, y1 - 1], outline=(0, 255, 0), width=2)
    if text:
        d.text((x0 + 2, max(0.0, y0 - 12)), text, fill=(0, 255, 0))
    return np.asarray(im)
