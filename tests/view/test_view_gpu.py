"""The viewer's render callback on CUDA with gsplat's rasterizer (skipped without a GPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_state import _camera, _scene

from realm.view import RenderConfig, render_frame

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]


@pytest.mark.parametrize("mode", ["selection", "rgb", "depth", "identity"])
def test_gsplat_frames_match_the_torch_backend(mode):
    s = _scene()
    seg = s.attributes["instance_id"].long()
    sel = seg == 2
    cam = _camera()
    cpu = render_frame(s, cam, mode=mode, selection=sel, segments=seg, cfg=RenderConfig(backend="torch"))
    gpu = render_frame(
        s.to("cuda"), cam, mode=mode, selection=sel, segments=seg, cfg=RenderConfig(backend="gsplat")
    )
    diff = np.abs(cpu.image.astype(int) - gpu.image.astype(int))
    assert (diff > 8).mean() < 0.01, (mode, diff.max())
