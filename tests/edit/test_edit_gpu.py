"""The edits on CUDA with gsplat's rasterizer (skipped without a GPU)."""

from __future__ import annotations

import pytest
import torch
from _edit_scene import assert_untouched

from realm.edit import ClassicalImageEditor, StyleOptConfig, optimize_style, remove
from realm.render import render

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]


def test_optimize_style_on_gpu_keeps_other_rows(scene, target_mask, cameras):
    gpu = scene.to("cuda")
    cfg = StyleOptConfig(steps=60, lr=0.1, num_views=3, views_per_step=3, resolution=128, progress=False)
    res = optimize_style(
        gpu,
        target_mask.cuda(),
        cameras,
        ClassicalImageEditor(rgb=(0.95, 0.85, 0.1)),
        cfg=cfg,
        render_kw={"backend": "gsplat"},
    )
    assert_untouched(scene, type(res)(res.scene.to("cpu"), res.record, res.source_index, res.modified))
    assert res.record["loss_final_all_views"] < 0.2 * res.record["loss_first"]


def test_removal_footprint_on_gpu(scene, target_mask, cameras):
    gpu = scene.to("cuda")
    res = remove(gpu, target_mask.cuda())
    with torch.no_grad():
        before = render(
            gpu,
            cameras,
            features=target_mask.cuda().float()[:, None],
            backend="gsplat",
        )
        after = render(res.scene, cameras, backend="gsplat").colors
    foot = torch.nn.functional.max_pool2d((before.features[..., 0] > 0).float()[:, None], 5, 1, 2)[:, 0] > 0
    changed = (after - before.colors).abs().amax(-1) > 1e-4
    assert bool(changed.any()) and int((changed & ~foot).sum()) == 0
