"""Scene model (Gaussians + cameras), readers and writers.

Conventions (one inside, converted at the edges):

* World frame: whatever the source used (COLMAP's, or the transforms.json world); no re-centring.
* Cameras: **OpenCV** -- x right, y down, z forward (into the scene). ``world_to_cam`` is a 4x4 matrix
  mapping world points to camera coordinates. OpenGL/NeRF (x right, y up, z backward) sources are
  converted on read by flipping the camera's y and z axes.
* Intrinsics in pixels; the pixel centre of the top-left pixel is (0.5, 0.5) as in gsplat/COLMAP.
* Quaternions are (w, x, y, z), not necessarily normalised; scales are stored as natural logs;
  opacities as logits; SH coefficients as (N, K, 3) with K = (degree + 1)^2 in gsplat's real basis,
  ``sh[:, 0]`` being the DC term (colour = 0.5 + C0 * sh0).
"""

from realm.scene._cameras import Cameras
from realm.scene._gaussians import GaussianScene, sh_degree_from_k

__all__ = ["Cameras", "GaussianScene", "sh_degree_from_k"]
