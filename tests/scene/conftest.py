"""Shared fixtures for the scene I/O tests: the real data folder and small random scenes/cameras."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from realm.scene import Cameras, GaussianScene
from realm.scene._cameras import look_at

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # the repo's sibling shared/


@pytest.fixture
def data_dir() -> Path:
    """The real captures (../shared/data); tests using it skip when it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real data not found at {DATA}")
    return DATA


@pytest.fixture
def make_scene() -> Callable[..., GaussianScene]:
    def make(n: int = 40, sh_degree: int = 3, seed: int = 0) -> GaussianScene:
        g = torch.Generator().manual_seed(seed)
        k = (sh_degree + 1) ** 2
        return GaussianScene(
            means=torch.randn(n, 3, generator=g),
            quats=torch.randn(n, 4, generator=g),
            log_scales=torch.randn(n, 3, generator=g) - 3,
            opacity_logits=torch.randn(n, generator=g),
            sh=torch.randn(n, k, 3, generator=g),
        )

    return make


@pytest.fixture
def make_cameras() -> Callable[..., Cameras]:
    def make(
        c: int = 5, width: int = 64, height: int = 48, seed: int = 0, distortion: dict | None = None
    ) -> Cameras:
        rng = np.random.default_rng(seed)
        w2c = []
        for i in range(c):
            angle = 2 * np.pi * i / c
            eye = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.0 + rng.uniform(-0.5, 0.5)])
            w2c.append(look_at(eye, rng.normal(0, 0.1, 3)))
        return Cameras(
            world_to_cam=np.stack(w2c),
            fx=rng.uniform(50, 70, c),
            fy=rng.uniform(50, 70, c),
            cx=width / 2 + rng.uniform(-2, 2, c),
            cy=height / 2 + rng.uniform(-2, 2, c),
            width=width,
            height=height,
            distortion=[dict(distortion or {"model": "PINHOLE"}) for _ in range(c)],
            names=[f"{i:04d}.png" for i in range(c)],
        )

    return make


@pytest.fixture
def write_images() -> Callable[[Path, list[str], int, int], None]:
    """Writes tiny PNG images (for loaders that look at image files)."""
    from PIL import Image

    def write(folder: Path, names: list[str], width: int, height: int) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for i, name in enumerate(names):
            Image.new("RGB", (width, height), (i * 40 % 256, 100, 200)).save(folder / name)

    return write
