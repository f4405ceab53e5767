"""A sparse point cloud (SfM points), as COLMAP's points3D or a coloured point PLY holds it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PointCloud:
    """P points with colours and, for COLMAP, reprojection errors and tracks.

    Attributes:
        xyz: (P, 3) float64 world positions.
        rgb: (P, 3) uint8 colours.
        error: (P,) float64 mean reprojection error in pixels (zeros where the source has none).
        ids: (P,) int64 point ids (COLMAP ``POINT3D_ID``; ``arange(P)`` where the source has none).
        track_offsets: (P + 1,) int64; point i's track is ``track_image_ids[o[i]:o[i+1]]``.
        track_image_ids: (T,) int32 image id of each observation.
        track_point2d_idx: (T,) int32 index of the observation among that image's 2D points.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray | None = None
    ids: np.ndarray | None = None
    track_offsets: np.ndarray | None = None
    track_image_ids: np.ndarray | None = None
    track_point2d_idx: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, np.float64).reshape(-1, 3)
        p = self.xyz.shape[0]
        self.rgb = np.asarray(self.rgb, np.uint8).reshape(p, 3)
        self.error = np.zeros(p) if self.error is None else np.asarray(self.error, np.float64).reshape(p)
        self.ids = np.arange(p, dtype=np.int64) if self.ids is None else np.asarray(self.ids, np.int64)
        if self.track_offsets is None:
            self.track_offsets = np.zeros(p + 1, np.int64)
        self.track_offsets = np.asarray(self.track_offsets, np.int64)
        t = int(self.track_offsets[-1])
        for name in ("track_image_ids", "track_point2d_idx"):
            value = getattr(self, name)
            setattr(self, name, np.zeros(t, np.int32) if value is None else np.asarray(value, np.int32))
        assert self.ids.shape == (p,), self.ids.shape
        assert self.track_offsets.shape == (p + 1,), self.track_offsets.shape
        assert self.track_image_ids.shape == self.track_point2d_idx.shape == (t,), (
            self.track_image_ids.shape,
            self.track_point2d_idx.shape,
            t,
        )

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def track_lengths(self) -> np.ndarray:
        """(P,) int64 number of observations of each point."""
        return np.diff(self.track_offsets)

    def track(self, i: int) -> np.ndarray:
        """(L, 2) int32 (image id, point2D index) observations of point ``i``."""
        s, e = self.track_offsets[i], self.track_offsets[i + 1]
        return np.stack([self.track_image_ids[s:e], self.track_point2d_idx[s:e]], axis=1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) of the points (zeros when empty)."""
        if len(self) == 0:
            return np.zeros(3), np.zeros(3)
        return self.xyz.min(0), self.xyz.max(0)
