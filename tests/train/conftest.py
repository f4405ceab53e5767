"""Fixtures of the trainer tests: a tiny synthetic capture rendered on the CPU, and the real data folder."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # the repo's sibling shared/


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 64x48 capture of a small procedural room: COLMAP sparse/0 (with SfM points), images/, split.json."""
    from realm.sim import SynthConfig, generate_scene, write_scene

    cfg = SynthConfig.preset(
        "small",
        seed=0,
        num_objects=3,
        width=64,
        height=48,
        num_train_views=10,
        num_test_views=3,
        gaussians_per_object=300,
        num_points3d=600,
    )
    out = tmp_path_factory.mktemp("capture") / "tiny"
    write_scene(generate_scene(cfg), out, device="cpu", render_backend="torch", progress=False)
    (out / "point_cloud.ply").unlink()  # a capture: cameras and images only
    return out


@pytest.fixture
def data_dir() -> Path:
    """The real captures (../shared/data); tests using it skip when it is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real data not found at {DATA}")
    return DATA
