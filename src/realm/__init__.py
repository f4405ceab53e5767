"""realm: open-world 3D reasoning segmentation and editing on 3D Gaussian Splatting scenes.

The public surface is small and re-exported here; everything else lives in private ``_modules``.
"""

from realm.errors import RealmError
from realm.scene import Cameras, GaussianScene

__version__ = "0.1.0"

__all__ = ["Cameras", "GaussianScene", "RealmError", "__version__"]
