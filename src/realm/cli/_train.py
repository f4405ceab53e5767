"""``realm train PATH --out OUT``: train a 3D Gaussian Splatting scene from a capture (docs/TRAINING.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm.train import TrainConfig


def train(
    path: tyro.conf.Positional[Path],
    out: Path,
    config: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig(),
    device: str = "auto",
    images: Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
) -> int:
    """Train 3D Gaussians on a capture folder (COLMAP sparse/0 + images, or transforms.json + images) and
    write OUT in the INRIA layout, itself a scene path for every other command.

    Args:
        path: the capture folder.
        out: output folder.
        config: training options (defaults: gsplat's simple_trainer).
        device: "auto", "cpu" or "cuda" (CUDA: gsplat; CPU: realm's torch renderer, small scenes only).
        images: the capture's images folder when not the default (e.g. images_4).
        resume: continue OUT's interrupted run from its last checkpoint.
        overwrite: replace an earlier output in OUT.
    """
    from realm.train import train_scene

    try:
        report = train_scene(
            path, out, config=config, device=device, images=images, resume=resume, overwrite=overwrite
        )
    except KeyboardInterrupt:
        print(f"interrupted: the last checkpoint in {out} is whole; continue with --resume")
        raise
    print(
        f"wrote {out}: {report['num_gaussians']} Gaussians, test PSNR {report['psnr']}, SSIM {report['ssim']}"
    )
    return 0
