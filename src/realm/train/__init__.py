"""Train a 3D Gaussian Splatting scene from a capture (images + cameras); see docs/TRAINING.md.

:func:`train_scene` reads a capture folder, fits Gaussians (gsplat's rasterizer and densification
strategies on CUDA, realm's torch renderer and :class:`SimpleDensifier` on the CPU) and writes an INRIA /
gsplat output folder that every realm command takes as a scene path.
"""

from realm.train._config import TrainConfig
from realm.train._data import Capture, load_capture
from realm.train._loop import evaluate, train_scene
from realm.train._metrics import psnr, ssim
from realm.train._strategy import SimpleDensifier

__all__ = [
    "Capture",
    "SimpleDensifier",
    "TrainConfig",
    "evaluate",
    "load_capture",
    "psnr",
    "ssim",
    "train_scene",
]
