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
