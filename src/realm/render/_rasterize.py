"""Tile-based alpha compositing in pure PyTorch with a hand-written backward pass.

Semantics are those of gsplat's ``rasterize_to_pixels_3dgs_fwd_kernel`` (gsplat 1.5):

* pixel centres at (j + 0.5, i + 0.5); ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` with dx = mean - pixel;
* ``alpha = min(0.999, opacity * exp(-sigma))``; contributions with ``sigma < 0`` or
  ``alpha < 1/255`` are skipped;
* front to back in depth order: ``next_T = T (1 - alpha)``; if ``next_T <= 1e-4`` the pixel is done
  *before* adding that Gaussian; ``colour = sum alpha_i T_i c_i + T_final * background``,
  ``alpha_out = 1 - T_final``.

How it is vectorised: Gaussians are binned to 16x16 tiles by their bounding box and depth-sorted per
tile. Tiles are sorted by list length and processed in chunks (tiles of similar length together,
padded to a common length); inside a chunk the lists are walked in segments of S Gaussians, each
segment fully vectorised over (tiles, S, pixels). Transmittance inside a segment is an exclusive
cumulative product; early termination is emulated exactly by masking: the running product of all
(1 - alpha) is monotone, so "not yet done" is ``running product > 1e-4``. A chunk stops as soon as
every pixel in it is done. The backward pass recomputes each segment front to back, using
``suffix sums = total - prefix sums`` (the total is known from the forward output), so memory stays
bounded by one segment whatever the scene size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from realm.render._projection import ALPHA_THRESHOLD

MAX_ALPHA = 0.999
"""Per-contribution alpha is clamped to this (gsplat)."""

T_TERMINATE = 1e-4
"""A pixel stops compositing before the Gaussian that would bring its transmittance to <= this."""


@dataclass(frozen=True)
class RasterConfig:
    """Knobs of the tiled PyTorch rasteriser (speed/memory only; results do not depend on them)."""

    tile_size: int = 16
    """Tile side in pixels (gsplat's default)."""
    segment: int = 32
    """Gaussians per tile processed in one vectorised step (smaller: finer early termination)."""
    chunk_elements: int = 1 << 21
    """Upper bound on tiles x segment x pixels per step (bounds the working memory)."""


@dataclass(frozen=True)
class TileBins:
    """Depth-sorted Gaussian lists per tile, for C images of H x W.

    Attributes:
        flat_ids: (M,) int64 index into the flattened (C * N) Gaussians, grouped by tile, each group
            sorted front to back.
        tile_starts: (C * TH * TW,) int64 offset of each tile's group in ``flat_ids``.
        tile_counts: (C * TH * TW,) int64 group sizes.
        order: (K,) int64 non-empty tiles sorted by decreasing count.
        tiles_w, tiles_h: tiles per row / column.
    """

    flat_ids: Tensor
    tile_starts: Tensor
    tile_counts: Tensor
    order: Tensor
    tiles_w: int
    tiles_h: int


@torch.no_grad()
def bin_gaussians(
    means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int, tile_size: int = 16
) -> TileBins:
    """Assign each visible Gaussian to every tile its bounding box touches (gsplat's ``isect_tiles``
    rule: tiles ``floor((m - r) / ts) .. ceil((m + r) / ts)`` exclusive), depth-sorted per tile.

    Args:
        means2d: (C, N, 2); radii: (C, N, 2) int (0 = culled); depths: (C, N).
    """
    c, n = depths.shape
    device = means2d.device
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    vis = (radii > 0).all(dim=-1).reshape(-1)
    ids = torch.nonzero(vis).squeeze(1)  # (V,) flat ids
    # front to back (stable: ties keep index order), then grouped by tile with a stable sort
    d = depths.detach().reshape(-1)[ids]
    ids = ids[torch.sort(d, stable=True).indices]
    m = means2d.detach().reshape(-1, 2)[ids].float()
    r = radii.reshape(-1, 2)[ids].float()
    x0 = torch.floor((m[:, 0] - r[:, 0]) / tile_size).clamp(0, tw).long()
    x1 = torch.ceil((m[:, 0] + r[:, 0]) / tile_size).clamp(0, tw).long()
    y0 = torch.floor((m[:, 1] - r[:, 1]) / tile_size).clamp(0, th).long()
    y1 = torch.ceil((m[:, 1] + r[:, 1]) / tile_size).clamp(0, th).long()
    nx, ny = x1 - x0, y1 - y0
    counts = nx * ny
    total = int(counts.sum())
    gi = torch.repeat_interleave(torch.arange(ids.numel(), device=device), counts, output_size=total)
    first = torch.cumsum(counts, 0) - counts
    k = torch.arange(total, device=device) - first[gi]
    tx = x0[gi] + k % nx[gi]
    ty = y0[gi] + torch.div(k, nx[gi], rounding_mode="floor")
    cam = ids[gi] // n
    tile = (cam * th + ty) * tw + tx
    tile_sorted, perm = torch.sort(tile, stable=True)
    flat_ids = ids[gi[perm]]
    tile_counts = torch.bincount(tile_sorted, minlength=c * th * tw)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts
    nonempty = torch.nonzero(tile_counts).squeeze(1)
    order = nonempty[torch.sort(tile_counts[nonempty], descending=True, stable=True).indices]
    return TileBins(flat_ids, tile_starts, tile_counts, order, tw, th)


@dataclass(frozen=True)
class _Chunk:
    tiles: Tensor  # (B,) global tile ids
    ids: Tensor  # (B, L) flat Gaussian ids (0 where padded)
    valid: Tensor  # (B, L) bool
    seg: int


def _chunks(bins: TileBins, cfg: RasterConfig) -> list[_Chunk]:
    pix = cfg.tile_size * cfg.tile_size
    order = bins.order
    counts = bins.tile_counts[order].tolist()
    out: list[_Chunk] = []
    i = 0
    device = bins.flat_ids.device
    while i < len(counts):
        length = counts[i]
        seg = min(cfg.segment, length)
        b = max(1, cfg.chunk_elements // (seg * pix))
        tiles = order[i : i + b]
        lens = bins.tile_counts[tiles]
        ar = torch.arange(length, device=device)
        valid = ar[None, :] < lens[:, None]
        idx = (bins.tile_starts[tiles][:, None] + ar[None, :]).clamp_max(bins.flat_ids.numel() - 1)
        ids = torch.where(valid, bins.flat_ids[idx], torch.zeros_like(idx))
        out.append(_Chunk(tiles, ids, valid, seg))
        i += b
    return out


def _pixel_grid(bins: TileBins, tiles: Tensor, tile_size: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Pixel centres (B, P) x and y of the given global tile ids."""
    local = tiles % (bins.tiles_w * bins.tiles_h)
    ty, tx = local // bins.tiles_w, local % bins.tiles_w
    ar = torch.arange(tile_size, device=tiles.device, dtype=dtype) + 0.5
    py, px = torch.meshgrid(ar, ar, indexing="ij")  # (ts, ts)
    x = tx.to(dtype)[:, None] * tile_size + px.reshape(1, -1)
    y = ty.to(dtype)[:, None] * tile_size + py.reshape(1, -1)
    return x, y


def _segment_alpha(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    ids: Tensor,
    valid: Tensor,
    px: Tensor,
    py: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Alphas of one segment. ids/valid (B, S); px/py (B, P). Returns (dx, dy, vis, raw, alpha)
    each (B, S, P); ``alpha`` is clamped and zeroed where skipped."""
    m = means2d[ids]  # (B, S, 2)
    con = conics[ids]  # (B, S, 3)
    o = opacities[ids]  # (B, S)
    dx = m[..., 0, None] - px[:, None, :]
    dy = m[..., 1, None] - py[:, None, :]
    a, b, c = con[..., 0, None], con[..., 1, None], con[..., 2, None]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    vis = torch.exp(-sigma)
    raw = o[..., None] * vis
    alpha = torch.clamp_max(raw, MAX_ALPHA)
    keep = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & valid[..., None]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    return dx, dy, vis, raw, alpha


def _transmittance(alpha: Tensor, t_run: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """alpha (B, S, P), running product t_run (B, P) -> (T before each (B, S, P), next_T, alive)."""
    one_minus = 1.0 - alpha
    next_t = t_run[:, None, :] * torch.cumprod(one_minus, dim=1)
    t_in = torch.cat([t_run[:, None, :], next_t[:, :-1]], dim=1)
    alive = next_t > T_TERMINATE
    return t_in, next_t, alive


def rasterize_forward(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    bins: TileBins,
    chunks: list[_Chunk],
    cfg: RasterConfig,
) -> tuple[Tensor, Tensor]:
    """Accumulated colours (C*TH*TW, P, D) without background, and final transmittance (.., P)."""
    n_tiles = bins.tile_counts.numel()
    pix = cfg.tile_size * cfg.tile_size
    d = colors.shape[-1]
    dtype = colors.dtype
    acc = torch.zeros(n_tiles, pix, d, dtype=dtype, device=colors.device)
    t_final = torch.ones(n_tiles, pix, dtype=dtype, device=colors.device)
    for ch in chunks:
        px, py = _pixel_grid(bins, ch.tiles, cfg.tile_size, dtype)
        t_run = torch.ones_like(px)  # product over every non-skipped (1 - alpha), terminators included
        t_alive = torch.ones_like(px)  # transmittance after the contributions actually added
        out = torch.zeros(px.shape[0], pix, d, dtype=dtype, device=colors.device)
        for s0 in range(0, ch.ids.shape[1], ch.seg):
            ids, valid = ch.ids[:, s0 : s0 + ch.seg], ch.valid[:, s0 : s0 + ch.seg]
            _, _, _, _, alpha = _segment_alpha(means2d, conics, opacities, ids, valid, px, py)
            t_in, next_t, alive = _transmittance(alpha, t_run)
            w = torch.where(alive, alpha * t_in, torch.zeros_like(alpha))  # (B, S, P)
            out += torch.bmm(w.transpose(1, 2), colors[ids])
            t_alive = torch.minimum(t_alive, torch.where(alive, next_t, torch.ones_like(next_t)).amin(dim=1))
            t_run = next_t[:, -1]
            if not bool((t_run > T_TERMINATE).any()):
                break
        acc[ch.tiles] = out
        t_final[ch.tiles] = t_alive
    return acc, t_final


def rasterize_backward(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    bins: TileBins,
    chunks: list[_Chunk],
    cfg: RasterConfig,
    acc: Tensor,
    t_final: Tensor,
    bg_tiles: Tensor | None,
    g_acc: Tensor,
    g_t: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gradients w.r.t. means2d, conics, opacities, colors (flattened over C * N) given
    gradients of ``acc`` (tiles, P, D) and of the final transmittance (tiles, P).

    ``bg_tiles`` (tiles, D) is the background of each tile's image (its effect on the output
    is folded into ``g_t`` by the caller, so it is unused here and kept for clarity).
    """
    del bg_tiles
    dtype = colors.dtype
    v_means = torch.zeros_like(means2d)
    v_conics = torch.zeros_like(conics)
    v_opac = torch.zeros_like(opacities)
    v_colors = torch.zeros_like(colors)
    ts = cfg.tile_size
    # pixel offsets from the tile centre; moments basis [1, x, y, x^2, xy, y^2] (P, 6)
    ar = torch.arange(ts, device=colors.device, dtype=dtype) + 0.5 - 0.5 * ts
    ly, lx = torch.meshgrid(ar, ar, indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    phi = torch.stack([torch.ones_like(lx), lx, ly, lx * lx, lx * ly, ly * ly], dim=-1)
    for ch in chunks:
        g = g_acc[ch.tiles]  # (B, P, D)
        gt = g_t[ch.tiles]  # (B, P)
        tf = t_final[ch.tiles]
        total = (g * acc[ch.tiles]).sum(-1)  # (B, P) = sum_i w_i (g . c_i)
        tail = gt * tf  # d L / d T_final * T_final
        if not bool(g.any()) and not bool(gt.any()):
            continue
        px, py = _pixel_grid(bins, ch.tiles, ts, dtype)
        cxt, cyt = px[:, :1] - lx[:1] + 0.0, py[:, :1] - ly[:1] + 0.0  # tile centres (B, 1)
        t_run = torch.ones_like(px)
        prefix = torch.zeros_like(px)
        for s0 in range(0, ch.ids.shape[1], ch.seg):
            ids, valid = ch.ids[:, s0 : s0 + ch.seg], ch.valid[:, s0 : s0 + ch.seg]
            _, _, vis, raw, alpha = _segment_alpha(means2d, conics, opacities, ids, valid, px, py)
            t_in, next_t, alive = _transmittance(alpha, t_run)
            w = torch.where(alive, alpha * t_in, torch.zeros_like(alpha))  # (B, S, P)
            col = colors[ids]  # (B, S, D)
            gc = torch.bmm(col, g.transpose(1, 2))  # (B, S, P): g . c_i
            pre = prefix[:, None, :] + torch.cumsum(w * gc, dim=1)  # inclusive prefix
            after = total[:, None, :] - pre  # sum over k > i of w_k (g . c_k)
            # d out / d alpha_i = T_i c_i - (sum_{k>i} w_k c_k + T_final * dL/dT_final) / (1 - alpha_i)
            v_alpha = t_in * gc - (after + tail[:, None, :]) / (1.0 - alpha)
            v_alpha = torch.where(alive & (alpha > 0) & (raw < MAX_ALPHA), v_alpha, torch.zeros_like(v_alpha))
            v_col = torch.bmm(w, g)  # (B, S, D)
            v_o = (v_alpha * vis).sum(-1)  # (B, S)
            v_sigma = -v_alpha * raw  # (B, S, P)
            mom = torch.matmul(v_sigma, phi)  # (B, S, 6)
            m = means2d[ids]
            con = conics[ids]
            mx, my = m[..., 0] - cxt, m[..., 1] - cyt  # means relative to the tile centre
            s0_, sx, sy, sxx, sxy, syy = mom.unbind(-1)
            sdx = mx * s0_ - sx  # sum v_sigma dx
            sdy = my * s0_ - sy
            sdxx = mx * mx * s0_ - 2 * mx * sx + sxx
            sdyy = my * my * s0_ - 2 * my * sy + syy
            sdxy = mx * my * s0_ - mx * sy - my * sx + sxy
            a, b, c = con.unbind(-1)
            v_m = torch.stack([a * sdx + b * sdy, b * sdx + c * sdy], dim=-1)
            v_c = torch.stack([0.5 * sdxx, sdxy, 0.5 * sdyy], dim=-1)
            flat = ids.reshape(-1)
            v_means.index_add_(0, flat, v_m.reshape(-1, 2))
            v_conics.index_add_(0, flat, v_c.reshape(-1, 3))
            v_opac.index_add_(0, flat, v_o.reshape(-1))
            v_colors.index_add_(0, flat, v_col.reshape(-1, v_col.shape[-1]))
            prefix = pre[:, -1]
            t_run = next_t[:, -1]
            if not bool((t_run > T_TERMINATE).any()):
                break
    return v_means, v_conics, v_opac, v_colors


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, bins, chunks, cfg):  # type: ignore[override]
        acc, t_final = rasterize_forward(means2d, conics, opacities, colors, bins, chunks, cfg)
        ctx.save_for_backward(means2d, conics, opacities, colors, acc, t_final)
        ctx.bins, ctx.chunks, ctx.cfg = bins, chunks, cfg
        return acc, t_final

    @staticmethod
    def backward(ctx, g_acc, g_t):  # type: ignore[override]
        means2d, conics, opacities, colors, acc, t_final = ctx.saved_tensors
        if g_acc is None:
            g_acc = torch.zeros_like(acc)
        if g_t is None:
            g_t = torch.zeros_like(t_final)
        v = rasterize_backward(
            means2d, conics, opacities, colors, ctx.bins, ctx.chunks, ctx.cfg, acc, t_final, None, g_acc, g_t
        )
        return (*v, None, None, None)


def rasterize(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    *,
    backgrounds: Tensor | None = None,
    cfg: RasterConfig = RasterConfig(),
) -> tuple[Tensor, Tensor]:
    """Composite C images of ``width`` x ``height`` (differentiable w.r.t. every tensor argument
    except ``radii``/``depths``, which only decide binning and order).

    Args:
        means2d: (C, N, 2); conics: (C, N, 3); opacities: (C, N); colors: (C, N, D);
        radii: (C, N, 2) int, 0 = culled; depths: (C, N) sort keys.
        backgrounds: optional (C, D) colour added with the final transmittance.

    Returns:
        images (C, H, W, D) and alphas (C, H, W, 1).
    """
    c, n, d = colors.shape
    assert means2d.shape == (c, n, 2) and conics.shape == (c, n, 3), (means2d.shape, conics.shape)
    assert opacities.shape == (c, n) and radii.shape == (c, n, 2), (opacities.shape, radii.shape)
    ts = cfg.tile_size
    bins = bin_gaussians(means2d, radii, depths, width, height, ts)
    chunks = _chunks(bins, cfg)
    acc, t_final = _RasterizeFn.apply(
        means2d.reshape(c * n, 2),
        conics.reshape(c * n, 3),
        opacities.reshape(c * n),
        colors.reshape(c * n, d),
        bins,
        chunks,
        cfg,
    )
    th, tw = bins.tiles_h, bins.tiles_w
    # (C*TH*TW, ts*ts, D) -> (C, TH*ts, TW*ts, D) -> crop
    img = acc.reshape(c, th, tw, ts, ts, d).permute(0, 1, 3, 2, 4, 5).reshape(c, th * ts, tw * ts, d)
    t = t_final.reshape(c, th, tw, ts, ts).permute(0, 1, 3, 2, 4).reshape(c, th * ts, tw * ts)
    img, t = img[:, :height, :width], t[:, :height, :width, None]
    if backgrounds is not None:
        assert backgrounds.shape == (c, d), backgrounds.shape
        img = img + t * backgrounds[:, None, None, :]
    return img, 1.0 - t
