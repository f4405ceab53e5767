"""Feature rendering with frozen geometry: set up once per set of views, then cheap per call.

Identity-field training and mask refinement render new per-Gaussian features many times through the
same Gaussians and cameras. Everything but the features' blend (projection, culling, tile sorting, or
the whole compositing on the CPU) can then be done once:

* ``"torch"`` (any device): the views' sparse blend weights (:mod:`realm.render._weights`); a render is
  one sparse product per view.
* ``"gsplat"`` (CUDA), ``mode="raster"``: one gsplat ``rasterization`` call keeps its projected
  Gaussians and tile intersections; a render is gsplat's ``rasterize_to_pixels`` alone (forward and
  backward). Memory does not grow with the number of calls; each call re-walks the tiles.
* ``"gsplat"``, ``mode="weights"``: gsplat lists each pixel's contributing Gaussians once
  (``rasterize_to_indices_in_range``) and the weights of all views are stacked into one sparse matrix;
  a render is one sparse product (forward and backward). Far cheaper per call when few pixels are
  rendered many times (mask refinement), memory grows with the number of (pixel, Gaussian) pairs.

Both give the same maps as :func:`realm.render.render` with ``features=...``, differentiably with
respect to the features.
"""

from __future__ import annotations

import torch
from torch import Tensor

from realm.errors import ConfigError
from realm.render._api import common_size, resolve_backend
from realm.scene import Cameras, GaussianScene


class FrozenRaster:
    """C views of one size of a scene whose geometry does not change; see the module docstring.

    Build with :meth:`build`; :meth:`render` maps (N, D) features to (C, H, W, D) maps.
    """

    backend: str
    """'torch' (sparse weights per view), 'gsplat' (raster mode) or 'gsplat-weights'."""

    def __init__(self, backend: str, width: int, height: int, num_gaussians: int, state: dict) -> None:
        self.backend = backend
        self.width = width
        self.height = height
        self.num_gaussians = num_gaussians
        self._s = state

    @classmethod
    @torch.no_grad()
    def build(
        cls,
        scene: GaussianScene,
        cameras: Cameras,
        *,
        backend: str = "auto",
        near: float = 0.01,
        min_weight: float = 1e-3,
        mode: str = "raster",
    ) -> FrozenRaster:
        """Set up rasterisation of ``scene`` from ``cameras`` (all of one size) once.

        ``min_weight``: (sparse weights: 'torch', or gsplat with ``mode="weights"``) blend weights below
        this are dropped (each changes a rendered value by less than that); gsplat's ``"raster"`` mode
        keeps gsplat's own 1/255 alpha cut-off. ``mode``: 'raster' or 'weights' (gsplat only, see the
        module docstring; the torch backend always uses weights)."""
        if mode not in ("raster", "weights"):
            raise ConfigError(f"FrozenRaster mode {mode!r} is not 'raster' or 'weights'")
        width, height = common_size(cameras)
        dev = scene.device
        name = resolve_backend(backend, dev)
        geo = scene.detached()
        if name == "gsplat" and mode == "weights":
            from realm.render._weights import blend_weights_gsplat

            state = {"weights": [blend_weights_gsplat(geo, cameras, near=near, min_weight=min_weight)]}
            return cls("gsplat-weights", width, height, geo.num_gaussians, state)
        if name == "gsplat":
            from realm.render._weights import gsplat_setup

            meta = gsplat_setup(geo, cameras, near=near)
            keys = ("means2d", "conics", "opacities", "isect_offsets", "flatten_ids", "tile_size")
            state = {k: meta[k] for k in keys}
        else:
            from realm.render._weights import blend_weights

            state = {"weights": blend_weights(geo, cameras, near=near, min_weight=min_weight)}
        return cls(name, width, height, geo.num_gaussians, state)

    def render(self, features: Tensor) -> Tensor:
        """(N, D) per-Gaussian features -> (C, H, W, D) alpha-blended maps (no background)."""
        assert features.ndim == 2 and features.shape[0] == self.num_gaussians, (
            features.shape,
            self.num_gaussians,
        )
        s = self._s
        if self.backend == "gsplat":
            from gsplat.cuda._wrapper import rasterize_to_pixels

            c = s["means2d"].shape[0]
            colors = features[None].expand(c, -1, -1)
            img, _ = rasterize_to_pixels(
                s["means2d"],
                s["conics"],
                colors.contiguous(),
                s["opacities"],
                self.width,
                self.height,
                s["tile_size"],
                s["isect_offsets"],
                s["flatten_ids"],
            )
            return img
        if self.backend == "gsplat-weights":  # one stacked (C*H, W) matrix
            return s["weights"][0].render(features).reshape(-1, self.height, self.width, features.shape[1])
        return torch.stack([w.render(features) for w in s["weights"]])

    def columns(self, keep: Tensor) -> FrozenRaster | None:
        """The same views rendering the Gaussians ``keep`` ((K,) int64, ascending) alone: ``render(F)``
        of (K, D) features equals this raster's render of F scattered into ``keep``'s rows with zeros
        elsewhere (up to float rounding). None for gsplat's raster mode (its Gaussians are fixed)."""
        if self.backend == "gsplat":
            return None
        state = {"weights": [w.columns(keep) for w in self._s["weights"]]}
        return FrozenRaster(self.backend, self.width, self.height, len(keep), state)

    def weight_mass(self) -> Tensor:
        """(N,) each Gaussian's total blend weight over all views (pixel units)."""
        if self.backend != "gsplat":
            dev = self._s["weights"][0].vals.device if self._s["weights"] else "cpu"
            mass = torch.zeros(self.num_gaussians, device=dev)
            for w in self._s["weights"]:
                mass.index_add_(0, w.cols, w.vals)
            return mass
        ones = torch.ones(self.num_gaussians, 1, device=self._s["means2d"].device, requires_grad=True)
        with torch.enable_grad():
            self.render(ones).sum().backward()
        return ones.grad[:, 0]
