"""A batch of pinhole cameras in the OpenCV convention."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

# Axis flip between OpenCV (x right, y down, z forward) and OpenGL (x right, y up, z back) camera frames.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Cameras:
    """C cameras. All arrays are numpy float64 (exact I/O); convert with :meth:`viewmats` / :meth:`Ks`.

    Attributes:
        world_to_cam: (C, 4, 4) OpenCV world-to-camera matrices.
        fx, fy, cx, cy: (C,) intrinsics in pixels of the camera's own ``width`` x ``height``.
        width, height: (C,) int image size in pixels.
        distortion: per camera a dict of distortion parameters kept as read
            (e.g. ``{"model": "OPENCV", "k1": .., "k2": .., "p1": .., "p2": ..}``); rendering ignores it.
        image_paths: per camera the image file (resolved, may not exist) or None.
        names: per camera a name (image file name for captures).
    """

    world_to_cam: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    width: np.ndarray
    height: np.ndarray
    distortion: list[dict[str, Any]] = field(default_factory=list)
    image_paths: list[Path | None] = field(default_factory=list)
    names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.world_to_cam = np.asarray(self.world_to_cam, dtype=np.float64).reshape(-1, 4, 4)
        c = self.world_to_cam.shape[0]
        for name in ("fx", "fy", "cx", "cy"):
            setattr(self, name, np.broadcast_to(np.asarray(getattr(self, name), np.float64), (c,)).copy())
        for name in ("width", "height"):
            setattr(
                self, name, np.broadcast_to(np.asarray(getattr(self, name)).astype(np.int64), (c,)).copy()
            )
        if not self.distortion:
            self.distortion = [{} for _ in range(c)]
        if not self.image_paths:
            self.image_paths = [None] * c
        if not self.names:
            self.names = [f"view_{i:04d}" for i in range(c)]
        assert len(self.distortion) == len(self.image_paths) == len(self.names) == c, (
            len(self.distortion),
            len(self.image_paths),
            len(self.names),
            c,
        )

    def __len__(self) -> int:
        return int(self.world_to_cam.shape[0])

    def __getitem__(self, index: int | slice | np.ndarray | list[int]) -> Cameras:
        idx = np.arange(len(self))[index]
        idx = np.atleast_1d(idx)
        return Cameras(
            world_to_cam=self.world_to_cam[idx],
            fx=self.fx[idx],
            fy=self.fy[idx],
            cx=self.cx[idx],
            cy=self.cy[idx],
            width=self.width[idx],
            height=self.height[idx],
            distortion=[self.distortion[i] for i in idx],
            image_paths=[self.image_paths[i] for i in idx],
            names=[self.names[i] for i in idx],
        )

    @staticmethod
    def concat(cams: list[Cameras]) -> Cameras:
        return Cameras(
            world_to_cam=np.concatenate([c.world_to_cam for c in cams]),
            fx=np.concatenate([c.fx for c in cams]),
            fy=np.concatenate([c.fy for c in cams]),
            cx=np.concatenate([c.cx for c in cams]),
            cy=np.concatenate([c.cy for c in cams]),
            width=np.concatenate([c.width for c in cams]),
            height=np.concatenate([c.height for c in cams]),
            distortion=[d for c in cams for d in c.distortion],
            image_paths=[p for c in cams for p in c.image_paths],
            names=[n for c in cams for n in c.names],
        )

    # ------------------------------------------------------------------ geometry
    @property
    def cam_to_world(self) -> np.ndarray:
        """(C, 4, 4) OpenCV camera-to-world."""
        return np.linalg.inv(self.world_to_cam)

    @property
    def centers(self) -> np.ndarray:
        """(C, 3) camera centres in world coordinates."""
        return self.cam_to_world[:, :3, 3]

    @property
    def forward(self) -> np.ndarray:
        """(C, 3) unit viewing directions (camera +z) in world coordinates."""
        return self.cam_to_world[:, :3, 2]

    def K(self) -> np.ndarray:
        """(C, 3, 3) intrinsic matrices."""
        k = np.zeros((len(self), 3, 3))
        k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = self.fx, self.fy, self.cx, self.cy, 1.0
        return k

    def viewmats(self, device: torch.device | str = "cpu") -> Tensor:
        """(C, 4, 4) float32 world-to-camera tensor (gsplat's ``viewmats``)."""
        return torch.as_tensor(self.world_to_cam, dtype=torch.float32, device=device)

    def Ks(self, device: torch.device | str = "cpu") -> Tensor:
        """(C, 3, 3) float32 intrinsics tensor (gsplat's ``Ks``)."""
        return torch.as_tensor(self.K(), dtype=torch.float32, device=device)

    def scaled(self, factor: float) -> Cameras:
        """The same cameras at ``factor`` times the resolution (intrinsics scaled to match)."""
        w = np.maximum(1, np.round(self.width * factor)).astype(np.int64)
        h = np.maximum(1, np.round(self.height * factor)).astype(np.int64)
        return self.resized_to(w, h)

    def fit_max_side(self, max_side: int) -> Cameras:
        """These cameras downscaled so that each one's longer side is at most ``max_side`` pixels (never
        upscaled; intrinsics scaled to match)."""
        s = np.minimum(1.0, max_side / np.maximum(self.width, self.height).astype(np.float64))
        if (s >= 1.0).all():
            return self
        w = np.maximum(1, np.round(self.width * s)).astype(np.int64)
        h = np.maximum(1, np.round(self.height * s)).astype(np.int64)
        return self.resized_to(w, h)

    def resized_to(self, width: int | np.ndarray, height: int | np.ndarray) -> Cameras:
        """The same cameras rendered at exactly ``width`` x ``height``: one size for all, or (C,) sizes,
        one per camera (intrinsics scaled to match)."""
        width, height = np.full(len(self), width), np.full(len(self), height)
        sx, sy = width / self.width, height / self.height
        return Cameras(
            world_to_cam=self.world_to_cam.copy(),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self.cx * sx,
            cy=self.cy * sy,
            width=width,
            height=height,
            distortion=list(self.distortion),
            image_paths=list(self.image_paths),
            names=list(self.names),
        )

    @staticmethod
    def from_opengl_c2w(c2w: np.ndarray, **kwargs: Any) -> Cameras:
        """Build from OpenGL/NeRF camera-to-world matrices (C, 4, 4) or (C, 3, 4)."""
        c2w = np.asarray(c2w, np.float64)
        if c2w.shape[-2] == 3:
            bottom = np.broadcast_to(np.array([0, 0, 0, 1.0]), (*c2w.shape[:-2], 1, 4))
            c2w = np.concatenate([c2w, bottom], axis=-2)
        w2c = np.linalg.inv(c2w @ OPENGL_TO_OPENCV)
        return Cameras(world_to_cam=w2c, **kwargs)

    def to_opengl_c2w(self) -> np.ndarray:
        """(C, 4, 4) OpenGL/NeRF camera-to-world matrices."""
        return self.cam_to_world @ OPENGL_TO_OPENCV


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV world-to-camera 4x4 for a camera at ``eye`` looking at ``target`` (``up`` is world up)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return np.linalg.inv(c2w)
