"""Writing an edit: the edited 3DGS PLY, before/after pictures and an ``edit.json`` record."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._io import png_bytes
from realm._util import output_set, write_bytes_atomic, write_json_atomic
from realm.edit._optimize import pick_views, views_covering
from realm.edit._result import EditResult
from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene

EDITED_PLY = "edited.ply"
BEFORE_AFTER_PNG = "before_after.png"
EDIT_JSON = "edit.json"


@dataclass(frozen=True)
class EditOutputs:
    """Paths written by :func:`write_edit`."""

    ply: Path
    """The edited scene, a 3DGS PLY."""
    before_after: Path | None
    """PNG grid: one row per view, columns before | after; None when no camera was given."""
    record: Path
    """``edit.json``: the edit record plus the output file names."""


def render_rows(scene: GaussianScene, cameras: Cameras, **render_kw: Any) -> np.ndarray:
    """(C, H, W, 3) uint8 renders of ``scene`` (no gradients)."""
    from realm.render import render

    with torch.no_grad():
        colors = render(scene, cameras, depth="none", **render_kw).colors
    assert colors is not None
    return (colors.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def before_after_grid(
    original: GaussianScene, edited: GaussianScene, cameras: Cameras, *, gap: int = 4, **render_kw: Any
) -> np.ndarray:
    """(C*H + gaps, 2*W + gap, 3) uint8: per view a row ``before | after`` separated by white gaps."""
    before = render_rows(original, cameras, **render_kw)
    after = render_rows(edited, cameras, **render_kw)
    c, h, w, _ = before.shape
    grid = np.full((c * h + (c - 1) * gap, 2 * w + gap, 3), 255, np.uint8)
    for i in range(c):
        y = i * (h + gap)
        grid[y : y + h, :w] = before[i]
        grid[y : y + h, w + gap :] = after[i]
    return grid


def write_edit(
    result: EditResult,
    out_dir: str | Path,
    *,
    original: GaussianScene,
    cameras: Cameras | None,
    views: int = 3,
    resolution: int = 256,
    view_selection: str = "coverage",
    probe_cameras: int = 32,
    extra_record: dict[str, Any] | None = None,
    render_kw: dict[str, Any] | None = None,
) -> EditOutputs:
    """Write ``edited.ply`` (readable by ``realm.scene.read_ply``), ``before_after.png`` and ``edit.json``
    into ``out_dir``.

    The picture shows ``views`` cameras at ``resolution`` px (longest side): with ``view_selection=
    "coverage"`` those of ``probe_cameras`` evenly spaced candidates where the edited Gaussians (the
    original rows that are not untouched) cover the most pixels, with ``"even"`` evenly spaced ones.

    The files are one output set (:func:`realm._util.output_set`): ``out_dir`` holds this edit's files
    only, or -- after a failure or Ctrl-C -- the earlier complete set.
    """
    out = Path(out_dir)
    with output_set(out, command="realm edit", replaces=(EDITED_PLY, BEFORE_AFTER_PNG, EDIT_JSON)) as stage:
        outputs = _write_edit_files(
            result,
            stage,
            original=original,
            cameras=cameras,
            views=views,
            resolution=resolution,
            view_selection=view_selection,
            probe_cameras=probe_cameras,
            extra_record=extra_record,
            render_kw=render_kw,
        )
    return EditOutputs(
        ply=out / outputs.ply.name,
        before_after=out / outputs.before_after.name if outputs.before_after else None,
        record=out / outputs.record.name,
    )


def _write_edit_files(
    result: EditResult,
    out: Path,
    *,
    original: GaussianScene,
    cameras: Cameras | None,
    views: int,
    resolution: int,
    view_selection: str,
    probe_cameras: int,
    extra_record: dict[str, Any] | None,
    render_kw: dict[str, Any] | None,
) -> EditOutputs:
    from realm.scene import write_ply

    t0 = time.perf_counter()
    ply = out / EDITED_PLY
    write_ply(ply, result.scene.to("cpu"))
    t_ply = time.perf_counter()
    png: Path | None = None
    if cameras is not None and len(cameras) > 0:
        cands = cameras
        if view_selection == "coverage" and len(cameras) > views:
            affected = torch.ones(len(original), dtype=torch.bool)
            affected[result.source_index[result.untouched]] = False
            if bool(affected.any()):
                cands = pick_views(cameras, probe_cameras, max(int(cameras.width[0]), int(cameras.height[0])))
                cands = views_covering(
                    original,
                    affected.to(original.device),
                    cands,
                    views,
                    probe_resolution=48,
                    **(render_kw or {}),
                )
        elif view_selection not in ("coverage", "even"):
            raise ConfigError(f"view_selection {view_selection!r} is not 'coverage' or 'even'")
        cams = pick_views(cands, views, resolution)
        grid = before_after_grid(original, result.scene, cams, **(render_kw or {}))
        png = out / BEFORE_AFTER_PNG
        write_bytes_atomic(png, png_bytes(grid, optimize=True))
    t_png = time.perf_counter()
    record = dict(result.record)
    for key, value in (extra_record or {}).items():  # dicts (e.g. "inputs") are merged one level deep
        record[key] = (
            {**record[key], **value}
            if isinstance(record.get(key), dict) and isinstance(value, dict)
            else value
        )
    record["outputs"] = {"ply": ply.name, "before_after": png.name if png else None}
    record["timings_s"] = {**record.get("timings_s", {}), "write_ply": t_ply - t0, "pictures": t_png - t_ply}
    rec = out / EDIT_JSON
    write_json_atomic(rec, record)
    return EditOutputs(ply=ply, before_after=png, record=rec)
