"""One differentiable render API over two backends.

``render(scene, cameras, ...)`` -> :class:`RenderOutput`. Backends:

* ``"torch"``: pure-PyTorch reference (any device, CPU included), following gsplat's math.
* ``"gsplat"``: gsplat's CUDA rasterizer (only on CUDA; imported lazily, never built on a CPU machine).
* ``"auto"``: gsplat when the scene is on CUDA and gsplat is importable, else torch.

Helpers for other modules:

* :func:`project_means` -- pixel coordinates (C, N, 2) and camera depth (C, N) of the Gaussian centres.
* :func:`project_gaussians` -- gsplat's EWA projection (means2d, conics, depths, opacities, radii).
* :func:`eval_sh` / :func:`sh_to_rgb` -- SH evaluation in gsplat's basis, and its ``+0.5, clamp`` colour.
* :func:`render_id_map` -- per-pixel winning id (C, H, W) from per-Gaussian integer ids.
* :func:`colorize_ids` / :func:`colorize_features` -- false-colour uint8 RGB for id maps / feature maps.
"""

from realm.render._api import RenderOutput, available_backends, common_size, project_means, render
from realm.render._api import resolve_backend as resolve_backend
from realm.render._colormap import colorize_depth, colorize_features, colorize_ids
from realm.render._frozen import FrozenRaster as FrozenRaster
from realm.render._maps import render_id_map
from realm.render._projection import Projection, project_gaussians, quat_to_rotmat
from realm.render._rasterize import RasterConfig
from realm.render._rasterize import cpu_threads as cpu_threads
from realm.render._sh import eval_sh, sh_to_rgb
from realm.render._sh import sh_basis as sh_basis

__all__ = [
    "FrozenRaster",
    "sh_basis",
    "cpu_threads",
    "resolve_backend",
    "Projection",
    "RasterConfig",
    "RenderOutput",
    "available_backends",
    "colorize_depth",
    "colorize_features",
    "colorize_ids",
    "common_size",
    "eval_sh",
    "project_gaussians",
    "project_means",
    "quat_to_rotmat",
    "render",
    "render_id_map",
    "sh_to_rgb",
]
