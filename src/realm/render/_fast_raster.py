"""The default forward pass of the tiled PyTorch rasteriser: the reference walk of ``_rasterize.py``,
leaner.

Neither change alters a result beyond float rounding (tests/render/test_fast_raster.py compares both
paths on random scenes):

* :func:`bin_gaussians_culled` drops a (tile, Gaussian) pair when the Gaussian's alpha stays below
  1/255 at every pixel centre of the tile, from the minimum of its quadratic form over the tile's
  rectangle of pixel centres. gsplat's bounding box keeps every tile the box touches; for elongated or
  diagonal Gaussians many of them see nothing (about a quarter of the pairs of the synthetic room).
  Such a pair is skipped by the compositing anyway (alpha 0, a factor 1 on the transmittance), so
  dropping it changes nothing; the test keeps a float-rounding margin.
* :func:`rasterize_forward_fast` gathers each pair's parameters once (mean, the quadratic form's
  coefficients, log opacity, colour), pads short lists with a zero-opacity pair instead of masking,
  reuses its working buffers, holds a step in (S, P, B) layout (tiles innermost: contiguous broadcasts
  and running products) and takes longer steps once few tiles are left. Per contribution it computes
  the same numbers as the reference, in the same order; only the grouping of the colour sums differs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from realm.render._projection import ALPHA_THRESHOLD
from realm.render._rasterize import (
    LOG_FLOOR,
    MAX_ALPHA,
    T_TERMINATE,
    RasterConfig,
    TileBins,
    _below,
    _flush,
    group_pairs,
    tile_pairs,
)

CULL_MARGIN = 1e-3
"""A pair is culled only if its best log alpha over the tile is below log(1/255) by this much..."""

CULL_MARGIN_REL = 1e-5
"""... plus this fraction of the quadratic form's size over the tile (float rounding of the
rasteriser's own evaluation grows with it)."""


MAX_SEGMENT_GROWTH = 8
"""Once few tiles are left, a step takes up to this many times ``RasterConfig.segment`` list positions
(as many as the working buffers of a full step hold): fewer, larger steps for the long lists."""


def _tile_origins(
    n_tiles: int, tw: int, th: int, tile_size: int, dtype: torch.dtype, device
) -> tuple[Tensor, Tensor]:
    """(n_tiles,) x and y pixel coordinates of each tile's top-left corner (tiles of C images)."""
    local = torch.arange(n_tiles, device=device) % (tw * th)
    x0 = (local % tw).to(dtype) * tile_size
    y0 = torch.div(local, tw, rounding_mode="floor").to(dtype) * tile_size
    return x0, y0


def _edge_min(a: Tensor, b: Tensor, c: Tensor, fixed: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """min over t in [lo, hi] of 0.5 a f^2 + b f t + 0.5 c t^2, with f = ``fixed`` (c > 0)."""
    t = torch.minimum(torch.maximum(-b * fixed / c, lo), hi)
    return 0.5 * a * fixed * fixed + b * fixed * t + 0.5 * c * t * t


def _gaussian_rows(means2d: Tensor, conics: Tensor, opacities: Tensor) -> Tensor:
    """(6, C * N) rows mean x, mean y, a, b, c, log opacity of the flattened Gaussians (gathers along
    contiguous rows are fast on the CPU; ops on strided columns of an (N, 6) table are ~5x slower)."""
    rows = torch.cat([means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1, 1)], 1)
    rows = rows.detach().T.contiguous()
    rows[5].log_()
    return rows


@torch.no_grad()
def bin_gaussians_culled(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int,
) -> TileBins:
    """:func:`realm.render._rasterize.bin_gaussians` without the pairs whose Gaussian reaches alpha
    1/255 at no pixel centre of the tile.

    Args:
        means2d: (C, N, 2); conics: (C, N, 3); opacities: (C, N); radii: (C, N, 2); depths: (C, N).
    """
    pairs = tile_pairs(means2d, radii, depths, width, height, tile_size)
    flat, tile, tw, th = pairs.flat, pairs.tile, pairs.tiles_w, pairs.tiles_h
    n_tiles = depths.shape[0] * th * tw
    if flat.numel():
        mx, my, a, b, c, log_o = _gaussian_rows(means2d, conics, opacities).index_select(1, flat)
        x0, y0 = (pairs.tx * tile_size).to(mx.dtype), (pairs.ty * tile_size).to(mx.dtype)
        # d = mean - pixel centre ranges over [lo, hi] (pixel centres x0 + 0.5 .. x0 + tile_size - 0.5)
        dx_lo, dx_hi = mx - (x0 + (tile_size - 0.5)), mx - (x0 + 0.5)
        dy_lo, dy_hi = my - (y0 + (tile_size - 0.5)), my - (y0 + 0.5)
        # a convex quadratic's minimum over a box: 0 if its centre is inside, else on one of the 4 edges
        sig = torch.minimum(
            torch.minimum(_edge_min(a, b, c, dx_lo, dy_lo, dy_hi), _edge_min(a, b, c, dx_hi, dy_lo, dy_hi)),
            torch.minimum(_edge_min(c, b, a, dy_lo, dx_lo, dx_hi), _edge_min(c, b, a, dy_hi, dx_lo, dx_hi)),
        )
        inside = (dx_lo <= 0) & (dx_hi >= 0) & (dy_lo <= 0) & (dy_hi >= 0)
        sig = torch.where(inside, 0.0, sig)
        ex, ey = torch.maximum(dx_lo.abs(), dx_hi.abs()), torch.maximum(dy_lo.abs(), dy_hi.abs())
        size = 0.5 * a.abs() * ex * ex + b.abs() * ex * ey + 0.5 * c.abs() * ey * ey
        keep = log_o - sig >= math.log(ALPHA_THRESHOLD) - CULL_MARGIN - CULL_MARGIN_REL * size
        kept = torch.nonzero(keep).squeeze(1)
        flat, tile = flat.index_select(0, kept), tile.index_select(0, kept)
    return group_pairs(flat, tile, n_tiles, tw, th)


def rasterize_forward_fast(
    means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, bins: TileBins, cfg: RasterConfig
) -> tuple[Tensor, Tensor]:
    """:func:`realm.render._rasterize.rasterize_forward`'s result (accumulated colours (C*TH*TW, P, D)
    without background, final transmittance (.., P)), computed leaner.

    A step holds S list positions of B tiles in (S, P, B) layout, tiles innermost: every broadcast of
    the separable quadratic form then runs over long contiguous rows (in (B, S, P) layout the
    innermost dimension is a tile row of ``tile_size`` pixels, and broadcasting over it is ~5x slower
    on the CPU), and the running product over S walks contiguous (P, B) slices.
    """
    dtype, dev = colors.dtype, colors.device
    ts, seg = cfg.tile_size, cfg.segment
    pix = ts * ts
    n_tiles, d = bins.tile_counts.numel(), colors.shape[-1]
    g = bins.flat_ids
    m_ = g.numel()
    # per pair: mean x, y, -a/2, -b, -c/2, log opacity, in rows (gathers along rows are the fast ones);
    # column m_ pads short lists (opacity 0: skipped)
    params = torch.empty(6, m_ + 1, dtype=dtype, device=dev)
    torch.index_select(_gaussian_rows(means2d, conics, opacities), 1, g, out=params[:, :m_])
    params[2].mul_(-0.5)
    params[3].neg_()
    params[4].mul_(-0.5)
    params[:5, m_] = 0.0
    params[5, m_] = -torch.inf
    # colours with a column of ones, which accumulates the sum of weights = 1 - final transmittance
    ext = torch.zeros(d + 1, m_ + 1, dtype=dtype, device=dev)  # (D + 1, pairs): gathers along rows
    ext[:d, :m_] = colors.T.contiguous().index_select(1, g)
    ext[d, :m_] = 1.0
    x0, y0 = _tile_origins(n_tiles, bins.tiles_w, bins.tiles_h, ts, dtype, dev)
    ar = torch.arange(ts, device=dev, dtype=dtype)[:, None] + 0.5
    xs_all, ys_all = ar + x0, ar + y0  # (ts, tiles) pixel centres of each tile's columns / rows
    acc = torch.zeros(n_tiles, d + 1, pix, dtype=dtype, device=dev)
    t_run = torch.ones(pix, n_tiles, dtype=dtype, device=dev)  # (P, tiles)
    thr = _below(ALPHA_THRESHOLD, dtype)
    pos_all = torch.arange(seg * MAX_SEGMENT_GROWTH, device=dev)[:, None]
    counts, starts = bins.tile_counts, bins.tile_starts
    active = torch.nonzero(counts).squeeze(1)
    step_elements = min(cfg.chunk_elements, cfg.fast_chunk_elements)
    batch = max(1, min(step_elements // (seg * pix), active.numel()))
    # working buffers of the largest step, reused by every step (fresh large tensors cost page faults)
    size = seg * pix * batch
    buf_alpha, buf_aux, buf_w = (torch.empty(size, dtype=dtype, device=dev) for _ in range(3))
    buf_prod = torch.empty(size + pix * batch, dtype=dtype, device=dev)
    s0 = 0
    while active.numel():
        # once few tiles are left, a step takes more list positions (fewer, larger steps)
        sl = seg
        while 2 * sl * active.numel() <= seg * batch and sl < seg * MAX_SEGMENT_GROWTH:
            sl *= 2
        pos = s0 + pos_all[:sl]  # (S, 1)
        for tiles in active.split(batch):
            bsz = tiles.numel()
            n_el = sl * pix * bsz
            cnt, st = counts.index_select(0, tiles), starts.index_select(0, tiles)
            idx = torch.where(pos < cnt, st + pos, m_).view(-1)  # (S * B,)
            mx, my, ha, nb, hc, lo = params.index_select(1, idx).view(6, sl, 1, bsz).unbind(0)
            dx = mx - xs_all.index_select(1, tiles)  # (S, ts, B) over columns
            dy = my - ys_all.index_select(1, tiles)  # (S, ts, B) over rows
            col = (ha * dx).mul_(dx)
            row = (hc * dy).mul_(dy).add_(lo)
            log_raw = buf_alpha[:n_el].view(sl, ts, ts, bsz)  # (S, rows, columns, B)
            torch.add(row[:, :, None], col[:, None], out=log_raw)
            log_raw.addcmul_((nb * dy)[:, :, None], dx[:, None])
            alpha = log_raw.clamp_min_(LOG_FLOOR).exp_().view(sl, pix, bsz)
            F.threshold_(alpha, thr, 0.0).clamp_max_(MAX_ALPHA)
            one_minus = torch.sub(1.0, alpha, out=buf_aux[:n_el].view(sl, pix, bsz))
            prod = buf_prod[: n_el + pix * bsz].view(sl + 1, pix, bsz)
            torch.index_select(t_run, 1, tiles, out=prod[0])
            steps, factors = prod.unbind(0), one_minus.unbind(0)
            for i in range(sl):
                torch.mul(steps[i], factors[i], out=steps[i + 1])
            alive = torch.gt(prod[1:], T_TERMINATE, out=one_minus)  # 1/0, in one_minus's buffer
            alpha.mul_(prod[:-1]).mul_(alive)
            w = buf_w[:n_el].view(bsz, sl * pix)
            w.copy_(alpha.view(sl * pix, bsz).T)  # (B, S * P): torch's transposing copy is fast
            # (B, D + 1, S), contiguous: torch's CPU bmm takes a slow per-matrix path on permuted batches
            colors_t = ext.index_select(1, idx).view(d + 1, sl, bsz).permute(2, 0, 1).contiguous()
            acc.index_add_(0, tiles, torch.bmm(colors_t, w.view(bsz, sl, pix)))
            t_run.index_copy_(1, tiles, _flush(prod[-1]))
        more = counts.index_select(0, active) > s0 + sl
        live = (t_run.index_select(1, active) > T_TERMINATE).any(dim=0)
        active = active[more & live]
        s0 += sl
    acc = acc.transpose(1, 2)
    return acc[..., :d].contiguous(), (1.0 - acc[..., d]).clamp_min(0.0)
