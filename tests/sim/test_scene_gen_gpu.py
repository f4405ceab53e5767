"""The generator on CUDA: gsplat-rendered ground truth agrees with the torch backend's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realm.sim import SynthConfig, generate_scene, load_ground_truth, write_scene

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


def test_gsplat_ground_truth_matches_torch(tmp_path):
    synth = generate_scene(SynthConfig.preset("small", seed=2, num_train_views=6, num_test_views=2))
    write_scene(synth, tmp_path / "gpu", render_backend="auto", device="cuda", progress=False)
    write_scene(synth, tmp_path / "cpu", render_backend="torch", device="cpu", progress=False)
    gpu, cpu = load_ground_truth(tmp_path / "gpu"), load_ground_truth(tmp_path / "cpu")
    for name in synth.cameras.names:
        assert (gpu.id_map(name) == cpu.id_map(name)).mean() > 0.99
    for view in gpu.split["test"]:
        a, b = gpu.test_masks(view), cpu.test_masks(view)
        for obj in set(a) & set(b):
            inter, union = np.logical_and(a[obj], b[obj]).sum(), np.logical_or(a[obj], b[obj]).sum()
            assert inter / union > 0.8, (view, obj)
