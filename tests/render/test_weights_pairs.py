"""pair_weights: the weights of gsplat-listed (Gaussian, pixel) pairs (the CUDA FrozenRaster's
'weights' mode) must equal the reference rasteriser's blend weights.

On the CPU the pair list cannot come from gsplat's ``rasterize_to_indices_in_range``; it is taken from
the reference's own weights (every composited pair), put in front-to-back order per pixel with pixels
interleaved, as gsplat lists them, and split into two batches as gsplat's batched walk does.
"""

from __future__ import annotations

import torch
from _render_ref import random_cameras, random_scene

from realm.render._projection import project_gaussians
from realm.render._weights import blend_weights, pair_weights


def test_pair_weights_match_reference_weights() -> None:
    scene = random_scene(800, seed=4, spread=0.8)
    cams = random_cameras(2, seed=5, width=48, height=40, dist=3.0)
    w, h = 48, 40
    ref = blend_weights(scene, cams, min_weight=0.0)
    proj = project_gaussians(
        scene.means, scene.quats, scene.scales, scene.opacities, cams.viewmats(), cams.Ks(), w, h
    )
    g_all, p_all, c_all, v_all = [], [], [], []
    for c, bw in enumerate(ref):
        g_all.append(bw.cols)
        p_all.append(bw.rows)
        c_all.append(torch.full_like(bw.rows, c))
        v_all.append(bw.vals)
    g, p, c, v = torch.cat(g_all), torch.cat(p_all), torch.cat(c_all), torch.cat(v_all)
    assert len(v) > 2000  # the views see many overlapping Gaussians
    depth = proj.depths[c, g]
    order = torch.argsort(depth)  # global front-to-back: each pixel's pairs in order, pixels interleaved
    g, p, c, v, depth = g[order], p[order], c[order], v[order], depth[order]
    # two batches: each pixel's nearer pairs first (as gsplat's range walk), transmittance carried over
    near = depth < depth.median()
    log_t = torch.zeros(2 * w * h, dtype=torch.float64)
    keys, gs, ws = [], [], []
    for part in (near, ~near):
        k, gi, wi = pair_weights(
            g[part], p[part], c[part], proj.means2d, proj.conics, proj.opacities, log_t, w, h
        )
        keys.append(k)
        gs.append(gi)
        ws.append(wi)
    key, gg, ww = torch.cat(keys), torch.cat(gs), torch.cat(ws)
    n = scene.num_gaussians
    got = dict(zip((key * n + gg).tolist(), ww.tolist(), strict=True))
    want = dict(zip((c * (w * h) * n + p * n + g).tolist(), v.tolist(), strict=True))
    assert got.keys() == want.keys()
    a = torch.tensor([got[k] for k in want])
    b = torch.tensor(list(want.values()))
    torch.testing.assert_close(a, b, atol=2e-6, rtol=1e-4)
    # transmittance left per pixel = 1 - alpha of the reference
    alpha = torch.stack([bw.alpha().reshape(-1) for bw in ref]).reshape(-1).double()
    torch.testing.assert_close(log_t.exp(), 1 - alpha, atol=1e-5, rtol=1e-4)
