"""``realm train`` on CUDA: gsplat's rasterizer with its DefaultStrategy and MCMCStrategy."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from realm.scene import load_scene
from realm.train import TrainConfig, train_scene

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


@pytest.mark.parametrize("strategy", ["default", "mcmc"])
def test_tiny_capture_trains_with_gsplat(strategy: str, tiny_capture: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(
        steps=600,
        eval_steps=(300,),
        checkpoint_every=200,
        sh_degree=1,
        sh_degree_interval=200,
        refine_start=100,
        refine_every=50,
        refine_stop=500,
        reset_every=10_000,
        strategy=strategy,
        cap_max=3_000,
    )
    report = train_scene(
        tiny_capture, tmp_path / "o", config=cfg, device="cuda", progress=False, log=lambda s: None
    )
    assert report["renderer"] == "gsplat" and report["peak_memory_gib"] > 0
    assert report["psnr"] > 22.0, report["psnr"]
    assert [e["step"] for e in report["evaluations"]] == [300, 600]
    if strategy == "mcmc":
        assert report["num_gaussians"] <= cfg.cap_max
    scene = load_scene(tmp_path / "o")
    assert scene.gaussians.num_gaussians == report["num_gaussians"]
