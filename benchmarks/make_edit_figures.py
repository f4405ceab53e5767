"""Before/after pictures of each edit (remove, replace, style) on a procedural synthetic scene.

    .venv/bin/python benchmarks/make_edit_figures.py --out docs/edits

Writes ``remove.png``, ``replace.png``, ``style.png``, ``style_optimize.png`` (rows: views; columns: before | after) and
``figures.json`` (the edit records and timings). Targets come from the scene's ground-truth instance ids;
the views are the cameras where the target covers the most pixels. Runs on CPU in a few minutes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from realm._io import png_bytes
from realm._util import write_bytes_atomic, write_json_atomic
from realm.edit import (
    BuiltinRecolourParser,
    ClassicalImageEditor,
    StyleOptConfig,
    asset_from_mask,
    instance_mask,
    optimize_style,
    recolour,
    remove,
    replace,
)
from realm.edit._optimize import views_covering
from realm.edit._write import before_after_grid
from realm.sim import SynthConfig, generate_scene


@dataclass(frozen=True)
class Args:
    out: Path = Path("docs/edits")
    """Output folder."""
    preset: str = "small"
    """Synthetic scene preset (small, default)."""
    seed: int = 0
    """Scene seed."""
    views: int = 2
    """Views per picture."""
    width: int = 240
    """Picture width of one view (pixels); the height follows the cameras' aspect ratio."""
    probe_width: int = 64
    """Render width used to find the views where the target is largest."""
    remove_target: str = "black_soda_can"
    """Instance removed."""
    replace_target: str = "blue_soda_can"
    """Instance replaced ..."""
    replace_asset: str = "grey_teddy_bear"
    """... by a copy of this instance."""
    style_target: str = "grey_teddy_bear"
    """Instance restyled."""
    style_instruction: str = "make it gold"
    """Recolour instruction."""
    optimize_target: str = "teal_gift_box"
    """Instance restyled by SH optimisation against 2D-edited renders ..."""
    optimize_instruction: str = "paint it purple"
    """... whose colour the classical 2D editor paints."""
    optimize_steps: int = 60
    """Adam steps of the optimisation (0 skips that picture)."""


def main(args: Args) -> int:
    t0 = time.perf_counter()
    synth = generate_scene(SynthConfig.preset(args.preset, seed=args.seed))
    scene, cams = synth.gaussians, synth.cameras
    ids = {i.name: i.id for i in synth.instances}
    for name in (args.remove_target, args.replace_target, args.replace_asset, args.style_target):
        if name not in ids:
            raise SystemExit(f"instance {name!r} is not in the scene; it has {', '.join(ids)}")
    labels = scene.attributes["instance_id"]

    def mask_of(name: str) -> torch.Tensor:
        return instance_mask(scene, ids[name])

    edits = {
        "remove": (
            mask_of(args.remove_target),
            lambda m: remove(scene, m, cleanup=True, labels=labels),
        ),
        "replace": (
            mask_of(args.replace_target),
            lambda m: replace(scene, m, asset_from_mask(scene, mask_of(args.replace_asset))),
        ),
        "style": (
            mask_of(args.style_target),
            lambda m: recolour(scene, m, args.style_instruction),
        ),
    }
    if args.optimize_steps > 0:
        rgb = BuiltinRecolourParser().parse(args.optimize_instruction).rgb
        opt = StyleOptConfig(steps=args.optimize_steps, num_views=6, views_per_step=2, resolution=128)
        edits["style_optimize"] = (
            mask_of(args.optimize_target),
            lambda m: optimize_style(scene, m, cams, ClassicalImageEditor(rgb=rgb), cfg=opt),
        )
    records = {"scene": {"preset": args.preset, "seed": args.seed, "num_gaussians": len(scene)}}
    w0, h0 = int(cams.width[0]), int(cams.height[0])
    for name, (mask, fn) in edits.items():
        t = time.perf_counter()
        result = fn(mask)
        views = views_covering(scene, mask, cams, args.views, probe_resolution=args.probe_width)
        views = views.resized_to(args.width, round(h0 * args.width / w0))
        grid = before_after_grid(scene, result.scene, views)
        path = args.out / f"{name}.png"
        data = png_bytes(grid, optimize=True)
        write_bytes_atomic(path, data)
        rec = dict(result.record)
        rec.pop("inputs", None)
        rec["views"] = list(views.names)
        rec["picture"] = {"file": path.name, "bytes": len(data), "size": [grid.shape[1], grid.shape[0]]}
        rec["seconds"] = time.perf_counter() - t
        records[name] = rec
        print(f"{name}: {path} ({len(data) / 1024:.0f} KB, {rec['seconds']:.1f} s)")
    records["total_seconds"] = time.perf_counter() - t0
    records["device"] = "cpu" if not torch.cuda.is_available() else torch.cuda.get_device_name()
    write_json_atomic(args.out / "figures.json", json.loads(json.dumps(records, default=_plain)))
    return 0


def _plain(o):
    if isinstance(o, np.generic | np.ndarray | torch.Tensor):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
