"""Per-pixel blend weights of the reference rasteriser, as a sparse (pixels x Gaussians) matrix.

With geometry frozen, rendering any per-Gaussian feature is a linear map: ``F_img = W @ F`` where
``W[p, i] = alpha_i(p) T_i(p)`` are the compositing weights (exactly those of :func:`realm.render.render`'s
torch backend). Computing W once per view turns every later feature render (identity-field training,
mask refinement) into one sparse matrix product, forward and backward: on the CPU that is orders of
magnitude cheaper than re-rasterising.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from realm.render._projection import project_gaussians
from realm.render._rasterize import RasterConfig, _flush, _segment, _Walker, bin_gaussians, cpu_threads
from realm.scene import Cameras, GaussianScene


@dataclass(frozen=True, eq=False)
class BlendWeights:
    """Sparse compositing weights of one view.

    rows: (M,) int64 pixel index p = y * W + x; cols: (M,) int64 Gaussian index; vals: (M,) float32
    weight; sorted by (row, col). :attr:`matrix` is the same as a (H*W, N) sparse CSR tensor.
    """

    rows: Tensor
    cols: Tensor
    vals: Tensor
    width: int
    height: int
    num_gaussians: int

    @property
    def nnz(self) -> int:
        return int(self.vals.numel())

    @functools.cached_property
    def matrix(self) -> Tensor:
        idx = torch.stack([self.rows, self.cols])
        shape = (self.height * self.width, self.num_gaussians)
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            return torch.sparse_coo_tensor(idx, self.vals, shape, is_coalesced=True).to_sparse_csr()

    @functools.cached_property
    def matrix_t(self) -> Tensor:
        """The (N, H*W) transpose as its own CSR tensor (the backward product; torch's own backward of a
        CSR product is some 20x slower)."""
        idx = torch.stack([self.cols, self.rows])
        shape = (self.num_gaussians, self.height * self.width)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return torch.sparse_coo_tensor(idx, self.vals, shape).coalesce().to_sparse_csr()

    def columns(self, keep: Tensor) -> BlendWeights:
        """The weights of the Gaussians ``keep`` ((K,) int64, ascending) alone, as a view of K Gaussians
        (Gaussian ``keep[j]`` becomes column j): ``W[:, keep] @ F[keep]``, the other Gaussians' share of
        each pixel left out (still in (row, col) order: the renumbering keeps the column order)."""
        new = torch.full((self.num_gaussians,), -1, dtype=torch.int64, device=self.cols.device)
        new[keep] = torch.arange(len(keep), device=self.cols.device)
        col = new[self.cols]
        sel = col >= 0
        return BlendWeights(self.rows[sel], col[sel], self.vals[sel], self.width, self.height, len(keep))

    def render(self, features: Tensor) -> Tensor:
        """(N, D) features -> (H, W, D) alpha-blended map (differentiable w.r.t. ``features``)."""
        if features.requires_grad and torch.is_grad_enabled():
            out = _SparseProduct.apply(self, features)
        else:
            out = self.matrix @ features
        return out.reshape(self.height, self.width, -1)

    def alpha(self) -> Tensor:
        """(H, W) accumulated opacity (sum of weights) -- equal to the render's alpha up to pruning."""
        ones = torch.ones(self.matrix.shape[1], 1, dtype=self.matrix.dtype, device=self.matrix.device)
        return self.render(ones)[..., 0]


class _SparseProduct(torch.autograd.Function):
    """W @ F with the backward W^T @ G through the precomputed transpose."""

    @staticmethod
    def forward(ctx, weights: BlendWeights, features: Tensor) -> Tensor:  # type: ignore[override]
        ctx.weights = weights
        return weights.matrix @ features

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        return None, ctx.weights.matrix_t @ grad.contiguous()


@torch.no_grad()
def blend_weights(
    scene: GaussianScene,
    cameras: Cameras,
    *,
    min_weight: float = 1e-3,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = 0.3,
    cfg: RasterConfig = RasterConfig(),
) -> list[BlendWeights]:
    """Blend weights of every camera (cameras may differ in size; each is rasterised on its own).

    Weights below ``min_weight`` are dropped (they change a rendered value by less than that).
    """
    out = []
    dev = scene.device
    for i in range(len(cameras)):
        cam = cameras[i]
        w, h = int(cam.width[0]), int(cam.height[0])
        proj = project_gaussians(
            scene.means,
            scene.quats,
            scene.scales,
            scene.opacities,
            cam.viewmats(dev),
            cam.Ks(dev),
            w,
            h,
            eps2d=eps2d,
            near=near,
            far=far,
        )
        n = scene.num_gaussians
        bins = bin_gaussians(proj.means2d, proj.radii, proj.depths, w, h, cfg.tile_size)
        means2d = proj.means2d.reshape(n, 2)
        conics = proj.conics.reshape(n, 3)
        opac = proj.opacities.reshape(n)
        rows, cols, vals = [], [], []
        with cpu_threads(cfg, dev):
            walker = _Walker(bins, cfg, means2d.dtype)
            ts = cfg.tile_size
            t_run = torch.ones(bins.tile_counts.numel(), walker.pix, dtype=means2d.dtype, device=dev)
            active = torch.nonzero(bins.tile_counts).squeeze(1)
            s0 = 0
            py_off = torch.div(torch.arange(walker.pix, device=dev), ts, rounding_mode="floor")
            px_off = torch.arange(walker.pix, device=dev) % ts
            while active.numel():
                for tiles, ids, valid, xs, ys in walker.batches(active, s0):
                    r = _segment(means2d, conics, opac, ids, valid, xs, ys, t_run[tiles])
                    wt = r["w"]  # (B, S, P)
                    b_i, s_i, p_i = torch.nonzero(wt > min_weight, as_tuple=True)
                    if b_i.numel():
                        tile = tiles[b_i]
                        tx = tile % bins.tiles_w
                        ty = torch.div(tile, bins.tiles_w, rounding_mode="floor")
                        x = tx * ts + px_off[p_i]
                        y = ty * ts + py_off[p_i]
                        keep = (x < w) & (y < h)
                        rows.append((y * w + x)[keep])
                        cols.append(ids[b_i, s_i][keep])
                        vals.append(wt[b_i, s_i, p_i][keep])
                    t_run[tiles] = _flush(r["next_t"][:, -1])
                active = walker.next_active(active, s0, t_run)
                s0 += walker.seg
        if rows:
            r_, c_, v_ = torch.cat(rows), torch.cat(cols), torch.cat(vals).float()
        else:
            r_ = c_ = torch.zeros(0, dtype=torch.int64, device=dev)
            v_ = torch.zeros(0, device=dev)
        order = torch.argsort(r_ * n + c_)  # (row, col) order; each pair occurs once
        out.append(BlendWeights(r_[order], c_[order], v_[order], w, h, n))
    return out


def pair_weights(
    g_ids: Tensor,
    p_ids: Tensor,
    c_ids: Tensor,
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    log_t: Tensor,
    width: int,
    height: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Compositing weights of listed (Gaussian, pixel, view) pairs, with gsplat's formulas.

    g_ids, p_ids, c_ids: (M,) Gaussian, row-major pixel and view index of each pair, each pixel's pairs in
    front-to-back order (pixels may interleave); means2d (C, N, 2), conics (C, N, 3), opacities (C, N)
    as projected by gsplat; log_t: (C*H*W,) float64 log transmittance of every pixel before these pairs,
    updated in place. Returns (key, gaussian, weight) per pair, sorted by key = view * H*W + pixel, where
    weight = alpha * T, alpha = min(0.999, o exp(-sigma)) at the pixel centre, T = the product of
    (1 - alpha) over the pixel's earlier pairs times its transmittance so far.
    """
    g_ids, p_ids, c_ids = g_ids.long(), p_ids.long(), c_ids.long()
    key = c_ids * (height * width) + p_ids
    # a stable sort groups the pairs by pixel and keeps their front-to-back order
    key, order = torch.sort(key, stable=True)
    g_ids, p_ids, c_ids = g_ids[order], p_ids[order], c_ids[order]
    px = (p_ids % width).to(means2d.dtype) + 0.5
    py = torch.div(p_ids, width, rounding_mode="floor").to(means2d.dtype) + 0.5
    m = means2d[c_ids, g_ids]
    co = conics[c_ids, g_ids]
    dx, dy = m[:, 0] - px, m[:, 1] - py
    sigma = 0.5 * (co[:, 0] * dx * dx + co[:, 2] * dy * dy) + co[:, 1] * dx * dy
    alpha = (opacities[c_ids, g_ids] * torch.exp(-sigma)).clamp_max(0.999)
    logs = torch.log1p(-alpha.double())
    # exclusive per-pixel prefix sums of log(1 - alpha)
    csum = torch.cumsum(logs, 0) - logs
    first = torch.ones_like(key, dtype=torch.bool)
    first[1:] = key[1:] != key[:-1]
    seg = torch.cumsum(first.long(), 0) - 1
    excl = csum - csum[first][seg]
    w = alpha * torch.exp(log_t[key] + excl).to(alpha.dtype)
    log_t.index_add_(0, key, logs)
    return key, g_ids, w


@torch.no_grad()
def gsplat_setup(scene: GaussianScene, cameras: Cameras, *, near: float = 0.01) -> dict:
    """gsplat's projection, culling and tile sorting of ``scene`` for ``cameras`` (one size, CUDA),
    without compositing anything but one dummy channel: the ``meta`` of ``gsplat.rasterization``
    (means2d, conics, opacities, isect_offsets, flatten_ids, tile_size, ...)."""
    from gsplat import rasterization

    from realm.render._api import _camera_tensors, common_size

    width, height = common_size(cameras)
    viewmats, ks = _camera_tensors(cameras, scene.device, scene.means.dtype)
    _, _, meta = rasterization(
        scene.means,
        scene.quats,
        scene.scales,
        scene.opacities,
        scene.means.new_zeros(scene.num_gaussians, 1),
        viewmats,
        ks,
        width,
        height,
        near_plane=near,
        packed=False,
        render_mode="RGB",
    )
    return meta


@torch.no_grad()
def blend_weights_gsplat(
    scene: GaussianScene,
    cameras: Cameras,
    *,
    min_weight: float = 1e-3,
    near: float = 0.01,
    batch_per_iter: int = 100,
) -> BlendWeights:
    """Blend weights of C cameras of one size from gsplat's CUDA rasteriser, stacked into one matrix.

    gsplat projects and sorts once; ``rasterize_to_indices_in_range`` lists every (Gaussian, pixel) pair
    its compositing would use (alpha >= 1/255, before transmittance 1e-4), in depth order per pixel; the
    weight ``alpha * T`` is computed here with gsplat's formulas. The result is one
    :class:`BlendWeights` of width W and height C*H (view c's rows are ``c*H .. c*H+H-1``), so rendering
    all views is a single sparse product.
    """
    from gsplat.cuda._wrapper import rasterize_to_indices_in_range

    from realm.render._api import common_size

    width, height = common_size(cameras)
    n, c = scene.num_gaussians, len(cameras)
    dev = scene.device
    meta = gsplat_setup(scene, cameras, near=near)
    means2d, conics = meta["means2d"].contiguous(), meta["conics"].contiguous()  # (C, N, 2), (C, N, 3)
    opac = meta["opacities"].contiguous()  # (C, N)
    offsets, flat, ts = meta["isect_offsets"], meta["flatten_ids"], meta["tile_size"]
    hw = height * width
    n_isects = int(flat.numel())
    ends = torch.cat([offsets.flatten()[1:], offsets.new_tensor([n_isects])])
    max_range = int((ends - offsets.flatten()).max()) if n_isects else 0
    num_batches = (max_range + ts * ts - 1) // (ts * ts)
    log_t = torch.zeros(c * hw, dtype=torch.float64, device=dev)  # log transmittance per pixel
    rows, cols, vals = [], [], []
    for step in range(0, num_batches, batch_per_iter):
        trans = log_t.exp().float().reshape(c, height, width)
        g_ids, p_ids, c_ids = rasterize_to_indices_in_range(
            step, step + batch_per_iter, trans, means2d, conics, opac, width, height, ts, offsets, flat
        )
        if g_ids.numel() == 0:
            break
        key, g_ids, w = pair_weights(g_ids, p_ids, c_ids, means2d, conics, opac, log_t, width, height)
        keep = w > min_weight
        # stacked rows: view c, pixel p -> (c*H + y)*W + x = c*H*W + p
        rows.append(key[keep])
        cols.append(g_ids[keep])
        vals.append(w[keep])
    if rows:
        r_, c_, v_ = torch.cat(rows), torch.cat(cols), torch.cat(vals)
    else:
        r_ = c_ = torch.zeros(0, dtype=torch.int64, device=dev)
        v_ = torch.zeros(0, device=dev)
    order = torch.argsort(r_ * n + c_)
    return BlendWeights(r_[order], c_[order], v_[order], width, c * height, n)
