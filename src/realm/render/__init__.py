"""One differentiable render API over two backends.

``render(scene, cameras, ...)`` -> :class:`RenderOutput`. Backends:

* ``"torch"``: pure-PyTorch reference (any device, CPU included), following gsplat's math.
* ``"gsplat"``: gsplat's CUDA rasterizer (only on CUDA; imported lazily, never built on a CPU machine).
* ``"auto"``: gsplat when the scene is on CUDA and gsplat is importable, else torch.
"""

from realm.render._api import RenderOutput, available_backends, render

__all__ = ["RenderOutput", "available_backends", "render"]
