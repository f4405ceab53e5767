"""Tile-based alpha compositing in pure PyTorch with a hand-written backward pass.

Semantics are those of gsplat's ``rasterize_to_pixels_3dgs_fwd_kernel`` (gsplat 1.5):

* pixel centres at (j + 0.5, i + 0.5); ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` with dx = mean - pixel;
* ``alpha = min(0.999, opacity * exp(-sigma))``; contributions with ``sigma < 0`` or
  ``alpha < 1/255`` are skipped;
* front to back in depth order: ``next_T = T (1 - alpha)``; if ``next_T <= 1e-4`` the pixel is done
  *before* adding that Gaussian; ``colour = sum alpha_i T_i c_i + T_final * background``,
  ``alpha_out = 1 - T_final``.

How it is vectorised: Gaussians are binned to 16x16 tiles by their bounding box (gsplat's rule) and
depth-sorted per tile. All tiles' lists are then walked together, front to back, S Gaussians at a
time ("wavefront"); each step is vectorised over (tiles, S, pixels), in batches bounded by
``RasterConfig.chunk_elements``. Tiles whose list is exhausted or whose pixels are all done drop out,
so the work follows the real per-tile lengths and early termination. Within a step the quadratic
form is separable over the tile's rows and columns, and transmittance is an exclusive running
product. Early termination is emulated exactly by masking: the running product of every
non-skipped (1 - alpha) is monotone, so a pixel still composites a Gaussian iff that product,
including the Gaussian, stays above 1e-4. The backward pass re-walks the lists front to back and
uses ``suffix sums = total - prefix sums`` (the total is known from the forward output), so memory
stays bounded by one step whatever the scene size.

Differences from gsplat, all at rounding level: ``alpha_out`` is computed as the sum of the weights
(equal to 1 - T_final up to float rounding), the quadratic form is evaluated in another order, and
``sigma < 0`` is not tested (conics are positive definite, so it only arises from rounding).

This walk is the reference. By default (``RasterConfig.fast``) the lists are first culled to the
pairs that reach alpha 1/255 at a pixel of their tile, and the forward pass is the leaner
``_fast_raster.py`` (the same numbers per contribution); the backward pass walks the culled lists
with the code here. ``fast=False`` runs the reference end to end.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from realm.render._projection import ALPHA_THRESHOLD

MAX_ALPHA = 0.999
"""Per-contribution alpha is clamped to this (gsplat)."""

T_TERMINATE = 1e-4
"""A pixel stops compositing before the Gaussian that would bring its transmittance to <= this."""

LOG_FLOOR = -30.0
"""log(opacity * exp(-sigma)) is floored here before exp (far below log(1/255); avoids denormals)."""


@dataclass(frozen=True)
class RasterConfig:
    """Knobs of the tiled PyTorch rasteriser (speed/memory only; results do not depend on them)."""

    tile_size: int = 16
    """Tile side in pixels (gsplat's default)."""
    segment: int = 16
    """Gaussians per tile processed in one vectorised step (smaller: finer early termination)."""
    chunk_elements: int = 1 << 21
    """Upper bound on tiles x segment x pixels per step (bounds the working memory)."""
    cpu_threads: int | None = 1
    """torch intra-op threads while compositing on the CPU (None: leave torch's setting). The work is
    many medium-sized operations; on a busy machine (load above the core count, e.g. tests run in
    parallel) several threads make it 5-10x *slower*, because every operation waits for a
    descheduled thread. Raise it on an idle many-core machine."""
    fast: bool = True
    """Drop the (tile, Gaussian) pairs that reach alpha 1/255 at no pixel of the tile and composite
    with the lean forward pass (``_fast_raster.py``); False: the reference walk over gsplat's
    bounding-box lists. Both give the same results up to float rounding."""
    fast_chunk_elements: int = 1 << 19
    """The fast path's steps hold at most this many (and at most ``chunk_elements``): its working
    buffers then stay in the CPU caches (1 << 19 drew the 320x240 synthetic room fastest on 1 and 2
    threads)."""


@dataclass(frozen=True)
class TileBins:
    """Depth-sorted Gaussian lists per tile, for C images of H x W.

    Attributes:
        flat_ids: (M,) int64 index into the flattened (C * N) Gaussians, grouped by tile, each group
            sorted front to back.
        tile_starts: (C * TH * TW,) int64 offset of each tile's group in ``flat_ids``.
        tile_counts: (C * TH * TW,) int64 group sizes.
        tiles_w, tiles_h: tiles per row / column.
    """

    flat_ids: Tensor
    tile_starts: Tensor
    tile_counts: Tensor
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
    p = tile_pairs(means2d, radii, depths, width, height, tile_size)
    return group_pairs(p.flat, p.tile, depths.shape[0] * p.tiles_h * p.tiles_w, p.tiles_w, p.tiles_h)


class TilePairs(NamedTuple):
    """(Gaussian, tile) pairs of C images, front to back (K pairs)."""

    flat: Tensor
    """(K,) int64 Gaussian index into the flattened (C * N) Gaussians."""
    tile: Tensor
    """(K,) int64 tile index into the (C * TH * TW) tiles."""
    tx: Tensor
    """(K,) int64 tile column in its image."""
    ty: Tensor
    """(K,) int64 tile row in its image."""
    tiles_w: int
    tiles_h: int


def _ranges(starts: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """For groups i of ``lengths[i]`` consecutive integers from ``starts[i]``: (group of each element,
    the integers), concatenated in group order."""
    total = int(lengths.sum())
    group = torch.repeat_interleave(
        torch.arange(lengths.numel(), device=lengths.device), lengths, output_size=total
    )
    first = torch.cumsum(lengths, 0) - lengths
    offset = torch.arange(total, device=lengths.device) - first.index_select(0, group)
    return group, starts.index_select(0, group) + offset


@torch.no_grad()
def tile_pairs(
    means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int, tile_size: int
) -> TilePairs:
    """Every (Gaussian, tile) pair of :func:`bin_gaussians`, Gaussians front to back."""
    c, n = depths.shape
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    vis = (radii > 0).all(dim=-1).reshape(-1)
    ids = torch.nonzero(vis).squeeze(1)  # (V,) flat ids
    # front to back (stable: ties keep index order); grouped by tile later with a stable sort
    d = depths.detach().reshape(-1).index_select(0, ids)
    ids = ids.index_select(0, torch.sort(d, stable=True).indices)
    m = means2d.detach().reshape(-1, 2).index_select(0, ids).float()
    r = radii.reshape(-1, 2).index_select(0, ids).float()
    x0 = torch.floor((m[:, 0] - r[:, 0]) / tile_size).clamp(0, tw).long()
    x1 = torch.ceil((m[:, 0] + r[:, 0]) / tile_size).clamp(0, tw).long()
    y0 = torch.floor((m[:, 1] - r[:, 1]) / tile_size).clamp(0, th).long()
    y1 = torch.ceil((m[:, 1] + r[:, 1]) / tile_size).clamp(0, th).long()
    # each Gaussian's tile rows, then each row's tiles (no integer division: slow on CPUs)
    row_g, ty_r = _ranges(y0, y1 - y0)
    pair_r, tx = _ranges(x0.index_select(0, row_g), (x1 - x0).index_select(0, row_g))
    flat = ids.index_select(0, row_g.index_select(0, pair_r))
    ty = ty_r.index_select(0, pair_r)
    tile = ty * tw + tx
    if c > 1:
        tile += torch.div(flat, n, rounding_mode="floor") * (th * tw)
    return TilePairs(flat, tile, tx, ty, tw, th)


def group_pairs(flat: Tensor, tile: Tensor, n_tiles: int, tw: int, th: int) -> TileBins:
    """:class:`TileBins` of (Gaussian, tile) pairs given front to back (a stable sort by tile keeps
    that order within each tile)."""
    tile_sorted, perm = torch.sort(tile, stable=True)
    flat_ids = flat.index_select(0, perm)
    tile_counts = torch.bincount(tile_sorted, minlength=n_tiles)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts
    return TileBins(flat_ids, tile_starts, tile_counts, tw, th)


class _Walker:
    """Walks every tile's list front to back, S Gaussians at a time, in batches of tiles.

    Step k processes list positions [k S, (k + 1) S) of every tile that still has Gaussians there and
    a pixel not yet done; finished tiles drop out, so work follows the real per-tile lengths.
    """

    def __init__(self, bins: TileBins, cfg: RasterConfig, dtype: torch.dtype):
        self.bins, self.cfg = bins, cfg
        ts = cfg.tile_size
        self.pix = ts * ts
        self.seg = cfg.segment
        self.batch = max(1, cfg.chunk_elements // (self.seg * self.pix))
        dev = bins.flat_ids.device
        ar = torch.arange(ts, device=dev, dtype=dtype) + 0.5
        oy, ox = torch.meshgrid(ar, ar, indexing="ij")
        self.off_x, self.off_y = ox.reshape(-1), oy.reshape(-1)  # pixel centres inside a tile (P,)
        self.ar_pix = ar  # (ts,) pixel-centre offsets of a tile's columns / rows
        self.ar_seg = torch.arange(self.seg, device=dev)
        self.dtype = dtype

    def batches(self, active: Tensor, s0: int) -> list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        """(tiles, ids (B, S), valid (B, S), x (B, ts), y (B, ts)) for each batch of ``active`` tiles;
        x / y are the pixel-centre coordinates of the tile's columns / rows."""
        b, ts = self.bins, self.cfg.tile_size
        out = []
        for tiles in active.split(self.batch):
            pos = s0 + self.ar_seg
            valid = pos[None, :] < b.tile_counts[tiles][:, None]
            idx = torch.where(valid, b.tile_starts[tiles][:, None] + pos[None, :], 0)
            ids = b.flat_ids[idx] if b.flat_ids.numel() else idx
            local = tiles % (b.tiles_w * b.tiles_h)
            x0 = (local % b.tiles_w).to(self.dtype) * ts
            y0 = torch.div(local, b.tiles_w, rounding_mode="floor").to(self.dtype) * ts
            out.append((tiles, ids, valid, x0[:, None] + self.ar_pix, y0[:, None] + self.ar_pix))
        return out

    def next_active(self, active: Tensor, s0: int, t_run: Tensor) -> Tensor:
        """Tiles with list entries beyond ``s0 + S`` and at least one pixel still compositing."""
        more = self.bins.tile_counts[active] > s0 + self.seg
        live = (t_run[active] > T_TERMINATE).any(dim=1)
        return active[more & live]


def _segment(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    ids: Tensor,
    valid: Tensor,
    xs: Tensor,
    ys: Tensor,
    t_run: Tensor,
) -> dict[str, Tensor]:
    """One segment of B tiles x S Gaussians x P pixels, in (B, S, P) layout.

    ``xs`` / ``ys`` (B, ts) are the pixel-centre coordinates of each tile's columns / rows; P = ts^2
    pixels in row-major order. The quadratic form is separable over the tile grid:
    -sigma = -(a/2) dx^2 - (c/2) dy^2 - b dy dx with dx depending on the column only and dy on the
    row only, so it costs two full-size operations.

    Contributions with sigma < 0 are not tested for: conics are positive definite (the 2D covariance
    includes the eps2d blur and Gaussians with det <= 0 are culled), so sigma >= 0 up to rounding.

    Returns ``alpha`` (clamped; 0 where skipped), ``one_minus`` (1 - alpha), ``t_in``
    (transmittance in front of each Gaussian, counting every earlier non-skipped one), ``next_t``
    (after it), ``alive`` (float 1/0: the pixel is still compositing), ``w`` (blend weight; 0 where
    skipped or the pixel is done), plus the gathered means ``m``, opacities ``o`` and conics ``con``."""
    m = means2d[ids]  # (B, S, 2)
    con = conics[ids]  # (B, S, 3)
    o = opacities[ids] * valid  # (B, S); padded slots get opacity 0 and are skipped
    dx = m[..., 0, None] - xs[:, None, :]  # (B, S, ts) over columns
    dy = m[..., 1, None] - ys[:, None, :]  # (B, S, ts) over rows
    a, b, c = con[..., 0, None], con[..., 1, None], con[..., 2, None]
    col_term = (-0.5 * a) * dx * dx  # (B, S, ts)
    row_term = (-0.5 * c) * dy * dy + torch.log(o)[..., None]  # log opacity folded in (-inf if padded)
    bsz, seg, ts = dx.shape
    log_raw = (row_term[..., :, None] + col_term[..., None, :]).addcmul_(
        (-b * dy)[..., :, None], dx[..., None, :]
    )
    # floor the exponent: anything below is skipped anyway (alpha < 1/255), and exp() of very negative
    # numbers returns denormals, which are ~10x slower to compute with on CPUs
    raw = torch.exp(log_raw.clamp_min_(LOG_FLOOR).reshape(bsz, seg, ts * ts))  # opacity * exp(-sigma)
    alpha = F.threshold(raw, _below(ALPHA_THRESHOLD, raw.dtype), 0.0).clamp_max_(MAX_ALPHA)
    one_minus = torch.sub(1.0, alpha)
    # transmittance, exclusive and inclusive, in one buffer; a Python loop over the S slices is ~3x
    # faster on CPU than torch.cumprod along a middle dimension
    prod = torch.empty(bsz, seg + 1, ts * ts, dtype=alpha.dtype, device=alpha.device)
    prod[:, 0] = t_run
    for i in range(seg):
        torch.mul(prod[:, i], one_minus[:, i], out=prod[:, i + 1])
    t_in, next_t = prod[:, :-1], prod[:, 1:]
    # early termination, exactly: the running product is monotone, so a pixel is still compositing
    # at a Gaussian iff the product *including* that Gaussian stays above the threshold (skipped
    # Gaussians have alpha 0, hence weight 0, whatever ``alive`` says)
    alive = _indicator(next_t, T_TERMINATE)
    w = (alpha * t_in).mul_(alive)
    return dict(
        alpha=alpha, one_minus=one_minus, t_in=t_in, next_t=next_t, alive=alive, w=w, o=o, con=con, m=m
    )


def _indicator(x: Tensor, threshold: float) -> Tensor:
    """Float 1/0 of ``x > threshold`` (on the CPU written straight into a float tensor: a bool mask
    and a conversion cost ~3x more)."""
    if x.device.type == "cpu":
        return torch.gt(x, threshold, out=torch.empty_like(x))
    return (x > threshold).to(x.dtype)


def _flush(t: Tensor) -> Tensor:
    """Running transmittance of finished pixels (<= T_TERMINATE) set to 0: they stay finished and
    their products never reach slow denormal numbers."""
    return F.threshold(t, T_TERMINATE, 0.0)


def _below(x: float, dtype: torch.dtype) -> float:
    """The largest ``dtype`` number below ``x`` (so that ``v > _below(x)`` means ``v >= x``)."""
    t = torch.tensor(x, dtype=dtype)
    return float(torch.nextafter(t, torch.tensor(-math.inf, dtype=dtype)))


def rasterize_forward(
    means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, bins: TileBins, cfg: RasterConfig
) -> tuple[Tensor, Tensor]:
    """Accumulated colours (C*TH*TW, P, D) without background, and final transmittance (.., P)."""
    n_tiles = bins.tile_counts.numel()
    walker = _Walker(bins, cfg, colors.dtype)
    d = colors.shape[-1]
    # an extra column of ones accumulates the sum of weights = 1 - final transmittance
    ext = torch.cat([colors, torch.ones_like(colors[:, :1])], dim=1)
    acc = torch.zeros(n_tiles, walker.pix, d + 1, dtype=colors.dtype, device=colors.device)
    t_run = torch.ones(n_tiles, walker.pix, dtype=colors.dtype, device=colors.device)
    active = torch.nonzero(bins.tile_counts).squeeze(1)
    s0 = 0
    while active.numel():
        for tiles, ids, valid, xs, ys in walker.batches(active, s0):
            r = _segment(means2d, conics, opacities, ids, valid, xs, ys, t_run[tiles])
            acc[tiles] += torch.bmm(r["w"].transpose(1, 2), ext[ids])
            t_run[tiles] = _flush(r["next_t"][:, -1])
        active = walker.next_active(active, s0, t_run)
        s0 += walker.seg
    return acc[..., :d], (1.0 - acc[..., d]).clamp_min(0.0)


def rasterize_backward(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    bins: TileBins,
    cfg: RasterConfig,
    acc: Tensor,
    t_final: Tensor,
    g_acc: Tensor,
    g_t: Tensor,
    colors_only: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gradients w.r.t. means2d, conics, opacities, colors (flattened over C * N) given the
    gradients of ``acc`` (tiles, P, D) and of the final transmittance (tiles, P). ``colors_only``: the
    geometry's gradients are not needed (returned as zeros) and only ``sum_p w_i(p) g(p)`` is computed,
    for a frozen geometry (about half the work).

    For a pixel with weights w_i = alpha_i T_i (front to back, only contributions actually added):
    d acc / d alpha_i = T_i c_i - (sum_{k>i} w_k c_k) / (1 - alpha_i) and
    d T_final / d alpha_i = -T_final / (1 - alpha_i); the suffix sums are ``total - prefix``.
    """
    walker = _Walker(bins, cfg, colors.dtype)
    v_means = torch.zeros_like(means2d)
    v_conics = torch.zeros_like(conics)
    v_opac = torch.zeros_like(opacities)
    v_colors = torch.zeros_like(colors)
    total = (g_acc * acc).sum(-1)  # (tiles, P): sum_i w_i (g . c_i)
    tail = g_t * t_final  # dL/dT_final * T_final
    # moments basis [1, x, y, x^2, xy, y^2] of the pixel offsets from the tile centre (P, 6)
    half = 0.5 * cfg.tile_size
    lx, ly = walker.off_x - half, walker.off_y - half
    phi = torch.stack([torch.ones_like(lx), lx, ly, lx * lx, lx * ly, ly * ly], dim=-1)
    t_run = torch.ones_like(total)
    prefix = torch.zeros_like(total)
    has_grad = (g_acc != 0).any(-1).any(-1) | (g_t != 0).any(-1)
    active = torch.nonzero((bins.tile_counts > 0) & has_grad).squeeze(1)
    s0 = 0
    while active.numel():
        for tiles, ids, valid, xs, ys in walker.batches(active, s0):
            r = _segment(means2d, conics, opacities, ids, valid, xs, ys, t_run[tiles])
            g = g_acc[tiles]  # (B, P, D)
            if colors_only:
                v_colors.index_add_(0, ids.reshape(-1), torch.bmm(r["w"], g).reshape(-1, colors.shape[1]))
                t_run[tiles] = _flush(r["next_t"][:, -1])
                continue
            w, t_in, alpha = r["w"], r["t_in"], r["alpha"]
            gc = torch.bmm(colors[ids], g.transpose(1, 2))  # (B, S, P): g . c_i
            pre = w * gc
            pre[:, 0] += prefix[tiles]
            for i in range(1, pre.shape[1]):  # inclusive prefix sums (faster than cumsum on CPU)
                pre[:, i] += pre[:, i - 1]
            after = total[tiles][:, None, :] - pre  # sum_{k>i} w_k (g . c_k)
            v_alpha = t_in * gc - (after + tail[tiles][:, None, :]) / r["one_minus"]
            # d alpha / d opacity = exp(-sigma) = alpha / opacity where the contribution is added and
            # alpha is not clamped (0 < alpha < MAX_ALPHA)
            unclamped = F.threshold(alpha.neg(), -MAX_ALPHA, 0.0).neg_()  # alpha, or 0 where clamped
            o = r["o"]
            inv_o = torch.where(o > 0, 1.0 / torch.where(o > 0, o, 1.0), 0.0)[..., None]  # 0 for padding
            u = (v_alpha * unclamped).mul_(r["alive"]).mul_(inv_o)
            mom = torch.matmul(u, phi)  # (B, S, 6); column 0 is dL/d opacity
            v_o = mom[..., 0]
            # d sigma: v_sigma = -opacity * u; moments of v_sigma about the tile centre
            ms = -o[..., None] * mom
            s_0, s_x, s_y, s_xx, s_xy, s_yy = ms.unbind(-1)
            cx = xs[:, :1] + (half - 0.5)  # tile centres (B, 1)
            cy = ys[:, :1] + (half - 0.5)
            mx, my = r["m"][..., 0] - cx, r["m"][..., 1] - cy  # means relative to the tile centre
            sdx = mx * s_0 - s_x  # sum_p v_sigma dx, dx = mean - pixel
            sdy = my * s_0 - s_y
            sdxx = mx * mx * s_0 - 2.0 * mx * s_x + s_xx
            sdyy = my * my * s_0 - 2.0 * my * s_y + s_yy
            sdxy = mx * my * s_0 - mx * s_y - my * s_x + s_xy
            a, b, c = r["con"].unbind(-1)
            flat = ids.reshape(-1)
            v_means.index_add_(
                0, flat, torch.stack([a * sdx + b * sdy, b * sdx + c * sdy], -1).reshape(-1, 2)
            )
            v_conics.index_add_(0, flat, torch.stack([0.5 * sdxx, sdxy, 0.5 * sdyy], -1).reshape(-1, 3))
            v_opac.index_add_(0, flat, (v_o * valid).reshape(-1))
            v_colors.index_add_(0, flat, torch.bmm(w, g).reshape(-1, colors.shape[1]))
            prefix[tiles] = pre[:, -1]
            t_run[tiles] = _flush(r["next_t"][:, -1])
        active = walker.next_active(active, s0, t_run)
        s0 += walker.seg
    return v_means, v_conics, v_opac, v_colors


@contextlib.contextmanager
def cpu_threads(cfg: RasterConfig, device: torch.device) -> Iterator[None]:
    """Temporarily use ``cfg.cpu_threads`` torch threads when working on the CPU."""
    n = cfg.cpu_threads
    old = torch.get_num_threads()
    if device.type != "cpu" or n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class _ThreadGate(torch.autograd.Function):
    """Identity on tensors whose *backward* sets torch's thread count: a gate on a subgraph's outputs
    switches to ``n`` threads when the backward pass enters the subgraph, and a gate on its inputs
    switches back when the backward pass leaves it (see :func:`thread_scoped`)."""

    @staticmethod
    def forward(ctx, n: int, *xs: Tensor):  # type: ignore[override]
        ctx.n = n
        return tuple(x.view_as(x) for x in xs)

    @staticmethod
    def backward(ctx, *gs):  # type: ignore[override]
        torch.set_num_threads(ctx.n)
        return (None, *gs)


def thread_scoped(cfg: RasterConfig, device: torch.device, inputs: list[Tensor], fn):
    """Run ``fn(*inputs) -> tuple of tensors`` with ``cfg.cpu_threads`` threads on the CPU, forward
    *and* backward: the backward pass switches to that many threads on entering the subgraph and
    back to the caller's setting on leaving it."""
    n, old = cfg.cpu_threads, torch.get_num_threads()
    if device.type != "cpu" or n is None or n == old:
        return fn(*inputs)
    diff = [i for i, x in enumerate(inputs) if x is not None and x.requires_grad]
    if diff and torch.is_grad_enabled():
        gated = _ThreadGate.apply(old, *[inputs[i] for i in diff])
        inputs = list(inputs)
        for i, x in zip(diff, gated, strict=True):
            inputs[i] = x
    with cpu_threads(cfg, device):
        outs = fn(*inputs)
    if diff and torch.is_grad_enabled():
        idx = [i for i, o in enumerate(outs) if isinstance(o, Tensor) and o.requires_grad]
        gated = _ThreadGate.apply(n, *[outs[i] for i in idx])
        outs = list(outs)
        for i, o in zip(idx, gated, strict=True):
            outs[i] = o
        outs = tuple(outs)
    return outs


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, bins, cfg):  # type: ignore[override]
        with cpu_threads(cfg, colors.device):
            if cfg.fast:
                from realm.render._fast_raster import rasterize_forward_fast

                acc, t_final = rasterize_forward_fast(means2d, conics, opacities, colors, bins, cfg)
            else:
                acc, t_final = rasterize_forward(means2d, conics, opacities, colors, bins, cfg)
        ctx.save_for_backward(means2d, conics, opacities, colors, acc, t_final)
        ctx.bins, ctx.cfg = bins, cfg
        return acc, t_final

    @staticmethod
    def backward(ctx, g_acc, g_t):  # type: ignore[override]
        means2d, conics, opacities, colors, acc, t_final = ctx.saved_tensors
        g_acc = torch.zeros_like(acc) if g_acc is None else g_acc.contiguous()
        g_t = torch.zeros_like(t_final) if g_t is None else g_t.contiguous()
        geometry = any(ctx.needs_input_grad[:3])
        with cpu_threads(ctx.cfg, colors.device):
            v = rasterize_backward(
                means2d,
                conics,
                opacities,
                colors,
                ctx.bins,
                ctx.cfg,
                acc,
                t_final,
                g_acc,
                g_t,
                colors_only=not geometry,
            )
        return (*v, None, None)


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
    if cfg.fast:
        from realm.render._fast_raster import bin_gaussians_culled

        bins = bin_gaussians_culled(means2d, conics, opacities, radii, depths, width, height, ts)
    else:
        bins = bin_gaussians(means2d, radii, depths, width, height, ts)
    acc, t_final = _RasterizeFn.apply(
        means2d.reshape(c * n, 2),
        conics.reshape(c * n, 3),
        opacities.reshape(c * n),
        colors.reshape(c * n, d),
        bins,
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
