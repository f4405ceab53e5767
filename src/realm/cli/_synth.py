"""``realm synth OUT --seed S --objects N``: write a procedural tabletop scene with ground truth."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import tyro


def synth(
    out: tyro.conf.Positional[Path],
    seed: int = 0,
    objects: int | None = None,
    resolution: tuple[int, int] | None = None,
    train_views: int | None = None,
    test_views: int | None = None,
    gaussians_per_object: int | None = None,
    preset: Literal["small", "default"] = "default",
    backend: str = "auto",
    device: str = "auto",
    overwrite: bool = False,
    preview: Path | None = None,
) -> int:
    """Write a procedural tabletop room built from 3D Gaussians, with its ground truth (see docs/SYNTH.md).

    Args:
        out: scene folder to create (written atomically).
        seed: seed of every random choice (same seed, same files).
        objects: number of queryable objects (default: the preset's).
        resolution: image width and height in pixels (default: the preset's).
        train_views: training cameras (default: the preset's).
        test_views: held-out cameras (default: the preset's).
        gaussians_per_object: Gaussian budget of a typical object (default: the preset's).
        preset: "default" (10 objects, ~55k Gaussians, 320x240) or "small" (7 objects, ~17k, 160x120).
        backend: renderer backend ("auto", "torch", "gsplat").
        device: "auto", "cpu" or "cuda".
        overwrite: replace ``out`` if it exists.
        preview: also write a contact sheet (RGB + id maps of a few views) to this PNG.
    """
    from realm.sim import SynthConfig, generate_scene, write_contact_sheet, write_scene

    changes: dict = {"seed": seed}
    if objects is not None:
        changes["num_objects"] = objects
    if resolution is not None:
        changes["width"], changes["height"] = resolution
    if train_views is not None:
        changes["num_train_views"] = train_views
    if test_views is not None:
        changes["num_test_views"] = test_views
    if gaussians_per_object is not None:
        changes["gaussians_per_object"] = gaussians_per_object
    config = SynthConfig.preset(preset, **changes)
    t0 = time.perf_counter()
    scene = generate_scene(config)
    t1 = time.perf_counter()
    write_scene(scene, out, render_backend=backend, device=device, overwrite=overwrite)
    t2 = time.perf_counter()
    kinds = {k: sum(i.kind == k for i in scene.instances) for k in ("object", "furniture", "room")}
    print(
        f"wrote {out}: {scene.gaussians.num_gaussians} Gaussians, {kinds['object']} objects "
        f"(+{kinds['furniture']} furniture, {kinds['room']} room surfaces), "
        f"{len(scene.train_cameras)} train + {len(scene.test_cameras)} test views at {config.width}x{config.height} "
        f"(built in {t1 - t0:.1f} s, rendered and written in {t2 - t1:.1f} s)"
    )
    print("objects: " + ", ".join(i.name for i in scene.objects))
    if preview is not None:
        write_contact_sheet(out, preview)
        print(f"preview: {preview}")
    return 0
