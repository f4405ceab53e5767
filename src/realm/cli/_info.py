"""``realm info PATH``: what a scene path holds (format, Gaussians, cameras, intrinsics, bounds)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from realm._util import json_dumps
from realm.scene import Cameras, LoadedScene, load_scene

MAX_LISTED_INTRINSICS = 8
"""Up to this many distinct intrinsics are listed one by one; more are summarised (min/median/max)."""


def _intrinsics_key(cams: Cameras, i: int) -> tuple:
    dist = tuple(sorted((k, v) for k, v in cams.distortion[i].items()))
    return (
        float(cams.fx[i]),
        float(cams.fy[i]),
        float(cams.cx[i]),
        float(cams.cy[i]),
        int(cams.width[i]),
        int(cams.height[i]),
        dist,
    )


def _camera_summary(cams: Cameras) -> dict[str, Any]:
    sizes = Counter(zip(cams.width.tolist(), cams.height.tolist(), strict=True))
    groups = Counter(_intrinsics_key(cams, i) for i in range(len(cams)))
    models = Counter(str(d.get("model", "PINHOLE")) for d in cams.distortion)
    out: dict[str, Any] = {
        "count": len(cams),
        "resolutions": [{"width": w, "height": h, "count": n} for (w, h), n in sorted(sizes.items())],
        "distortion_models": dict(sorted(models.items())),
        "distinct_intrinsics": len(groups),
    }
    if len(groups) <= MAX_LISTED_INTRINSICS:
        out["intrinsics"] = [
            {
                "fx": fx,
                "fy": fy,
                "cx": cx,
                "cy": cy,
                "width": w,
                "height": h,
                "distortion": dict(d),
                "count": n,
            }
            for (fx, fy, cx, cy, w, h, d), n in groups.items()
        ]
    else:
        out["intrinsics_summary"] = {
            k: {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}
            for k, v in (("fx", cams.fx), ("fy", cams.fy), ("cx", cams.cx), ("cy", cams.cy))
        }
    return out


def scene_summary(scene: LoadedScene) -> dict[str, Any]:
    """A JSON-ready summary of a loaded scene (what ``realm info --json`` prints)."""
    g = scene.gaussians
    out: dict[str, Any] = {
        "format": scene.format,
        "root": str(scene.root),
        "ply_path": str(scene.ply_path) if scene.ply_path else None,
        "cameras_path": str(scene.cameras_path) if scene.cameras_path else None,
        "images_dir": str(scene.images_dir) if scene.images_dir else None,
        "gaussians": None,
        "cameras": _camera_summary(scene.cameras),
        "points": len(scene.points) if scene.points is not None else None,
        "bounds": None,
        "notes": list(scene.notes),
    }
    if g is not None:
        out["gaussians"] = {
            "count": g.num_gaussians,
            "sh_degree": g.sh_degree,
            "ply_layout": g.meta.get("ply_layout"),
            "attributes": sorted(g.attributes),
            "dropped_invalid": int(g.meta.get("dropped_invalid", 0)),
        }
    if g is not None and g.num_gaussians:
        lo, hi = (t.double().numpy() for t in g.bounds())
        out["bounds"] = {"of": "gaussians", "min": lo.tolist(), "max": hi.tolist()}
    elif scene.points is not None and len(scene.points):
        lo, hi = scene.points.bounds()
        out["bounds"] = {"of": "sfm_points", "min": lo.tolist(), "max": hi.tolist()}
    elif len(scene.cameras):
        c = scene.cameras.centers
        out["bounds"] = {"of": "camera_centers", "min": c.min(0).tolist(), "max": c.max(0).tolist()}
    return out


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def _print_pretty(path: Path, s: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    con = Console(highlight=False, soft_wrap=True)
    con.print(f"[bold]{escape(str(path))}[/bold]  format: [cyan]{s['format']}[/cyan]")
    for key in ("ply_path", "cameras_path", "images_dir"):
        if s[key]:
            con.print(f"  {key.replace('_', ' ')}: {escape(s[key])}")
    g = s["gaussians"]
    if g is not None:
        extra = f", attributes: {', '.join(g['attributes'])}" if g["attributes"] else ""
        con.print(
            f"  gaussians: {g['count']:,}  SH degree {g['sh_degree']}  ({g['ply_layout']} layout{extra})"
        )
    c = s["cameras"]
    res = ", ".join(f"{r['width']}x{r['height']} ({r['count']})" for r in c["resolutions"])
    models = ", ".join(f"{m} ({n})" for m, n in c["distortion_models"].items())
    con.print(f"  cameras: {c['count']}  resolutions: {res or '-'}  models: {models or '-'}")
    if "intrinsics" in c and c["intrinsics"]:
        t = Table(
            "#", "fx", "fy", "cx", "cy", "size", "model", "cameras", title="intrinsics", title_justify="left"
        )
        for i, it in enumerate(c["intrinsics"]):
            size = f"{it['width']}x{it['height']}"
            model = str(it["distortion"].get("model", "-"))
            t.add_row(
                str(i), *map(_fmt, (it["fx"], it["fy"], it["cx"], it["cy"])), size, model, str(it["count"])
            )
        con.print(t)
        for i, it in enumerate(c["intrinsics"]):
            coeffs = " ".join(f"{k}={_fmt(v)}" for k, v in it["distortion"].items() if k != "model")
            if coeffs:
                con.print(f"  distortion #{i}: {coeffs}")
    elif "intrinsics_summary" in c:
        t = Table(
            "",
            "min",
            "median",
            "max",
            title=f"intrinsics ({c['distinct_intrinsics']} distinct)",
            title_justify="left",
        )
        for k, v in c["intrinsics_summary"].items():
            t.add_row(k, _fmt(v["min"]), _fmt(v["median"]), _fmt(v["max"]))
        con.print(t)
    if s["points"] is not None:
        con.print(f"  sfm points: {s['points']:,}")
    b = s["bounds"]
    if b is not None:
        lo, hi = (" ".join(_fmt(x) for x in b[k]) for k in ("min", "max"))
        con.print(f"  bounds ({b['of'].replace('_', ' ')}): min [{lo}]  max [{hi}]")
    for note in s["notes"]:
        con.print(f"  note: {escape(note)}")


def info(
    path: tyro.conf.Positional[Path],
    json: bool = False,
    images: str | None = None,
    check_images: bool = False,
) -> int:
    """Print what a scene path holds: format, Gaussians, cameras, intrinsics and bounds.

    Args:
        path: scene folder, .ply file, transforms.json, cameras.json or COLMAP model file.
        json: print exactly one JSON object instead of the pretty summary.
        images: images folder (relative to the scene folder, e.g. images_4) to resolve and size cameras by.
        check_images: fail if an image the cameras reference is missing.
    """
    scene = load_scene(path, images=images, check_images=check_images, require_cameras=False)
    summary = scene_summary(scene)
    if json:
        print(json_dumps(summary))
    else:
        _print_pretty(path, summary)
    return 0
