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

I/O: :func:`load_scene` for a scene path; :func:`read_ply` / :func:`write_ply` (3DGS PLY),
:func:`read_colmap` / :func:`write_colmap` (COLMAP sparse models), :func:`read_transforms` /
:func:`write_transforms` (instant-ngp / nerfstudio), :func:`read_inria_cameras` /
:func:`write_inria_cameras` (INRIA ``cameras.json``).
"""

from realm.scene._cameras import Cameras
from realm.scene._cameras import look_at as look_at
from realm.scene._colmap import ColmapCamera, ColmapImage, ColmapModel, read_colmap, write_colmap
from realm.scene._colmap import qvec_to_rotmat as qvec_to_rotmat
from realm.scene._colmap import rotmat_to_qvec as rotmat_to_qvec
from realm.scene._gaussians import SH_C0 as SH_C0
from realm.scene._gaussians import GaussianScene, sh_degree_from_k
from realm.scene._inria import read_inria_cameras, write_inria_cameras
from realm.scene._load import LoadedScene, load_scene, match_image_sizes, missing_images
from realm.scene._load import find_cameras as find_cameras
from realm.scene._load import find_gaussian_ply as find_gaussian_ply
from realm.scene._ply import read_ply, read_ply_points, write_ply
from realm.scene._points import PointCloud
from realm.scene._transforms import read_transforms, write_transforms

__all__ = [
    "look_at",
    "SH_C0",
    "find_cameras",
    "find_gaussian_ply",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
    "Cameras",
    "ColmapCamera",
    "ColmapImage",
    "ColmapModel",
    "GaussianScene",
    "LoadedScene",
    "PointCloud",
    "load_scene",
    "match_image_sizes",
    "missing_images",
    "read_colmap",
    "read_inria_cameras",
    "read_ply",
    "read_ply_points",
    "read_transforms",
    "sh_degree_from_k",
    "write_colmap",
    "write_inria_cameras",
    "write_ply",
    "write_transforms",
]
