"""The viewer's render callback, separate from the GUI: a browser camera -> realm Cameras -> a frame.

viser reports each tab's camera as a camera-to-world rotation (``wxyz``) and position in the OpenCV
convention (+z forward, +y down, +x right, the same as :class:`realm.Cameras`), a vertical field of
view and the canvas aspect. :func:`camera_from_view` turns that into one pinhole camera of a chosen
size; :func:`render_frame` draws it with :func:`realm.render.render` in one of the render modes;
:class:`AdaptiveResolution` picks the size of the frames drawn while the camera moves so that each
takes about a frame budget (full size once the camera stops); :class:`StopDetector` says when it has
stopped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from realm.scene import Cameras, GaussianScene, qvec_to_rotmat, rotmat_to_qvec

RenderMode = Literal["rgb", "selection", "depth", "identity"]
RENDER_MODES: dict[str, RenderMode] = {
    "RGB + selection": "selection",
    "RGB": "rgb",
    "depth": "depth",
    "identity field": "identity",
}
"""Panel label -> render mode."""


@dataclass(frozen=True)
class RenderConfig:
    """How the server draws frames for the browser."""

    max_side: int = 640
    """Longest side (pixels) of a still frame; the browser canvas's own size when that is smaller."""
    min_side: int = 64
    """Smallest longest side of a frame drawn while the camera moves."""
    moving_gaussians: int = 16384
    """Frames drawn while the camera moves show at most this many Gaussians, the most opaque and
    largest (0: all). With the PyTorch backend a frame's cost hardly falls with its size, because every
    Gaussian still fills a whole tile (a 64x48 frame of 52k Gaussians costs as much as a 320x240 one),
    so moving frames thin the scene instead; the full-size frame after a stop shows every Gaussian."""
    frame_budget_s: float = 0.05
    """Target time for one frame while the camera moves; the moving resolution adapts to meet it (a
    moving frame in flight when the camera stops delays the still frame by up to this much)."""
    still_after_s: float = 0.03
    """Shortest stop delay: a camera with no update for this long (or for ``stop_gap_factor`` times
    the browser's recent interval between camera messages, if longer) counts as stopped and gets a
    full-size frame."""
    stop_gap_factor: float = 2.0
    """The stop delay in units of the recent interval between camera messages (viser's client sends
    at most one every 20 ms while the camera moves)."""
    stop_max_s: float = 0.2
    """Longest stop delay; gaps between camera messages longer than this are pauses, not motion."""
    jpeg_quality: int = 90
    """JPEG quality of the frames sent to the browser."""
    selection_rgb: tuple[float, float, float] = (1.0, 0.15, 0.55)
    """Overlay colour of selected Gaussians (sRGB in [0, 1])."""
    selection_alpha: float = 0.6
    """Opacity of the selection overlay."""
    min_alpha: float = 0.5
    """Pixels whose rendered opacity is below this have no id (and no overlay)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Background colour behind the Gaussians (sRGB in [0, 1])."""
    backend: str = "auto"
    """Render backend: auto (gsplat on CUDA, else torch), torch or gsplat."""
    cpu_tile_size: int = 8
    """Tile side of the PyTorch rasteriser (results do not depend on it); 8 draws viewer-sized frames
    about 1.5x faster on a CPU than its default of 16. Ignored by gsplat."""

    cpu_segment: int = 16
    """Gaussians per tile in one vectorised step of the PyTorch rasteriser (speed only)."""
    cpu_fast_raster: bool = True
    """The PyTorch rasteriser's default path (tile lists culled to the pairs that reach a pixel, a
    lean forward pass); False: its reference walk (the same frames up to float rounding, ~2x slower)."""
    cpu_threads: int | None = 1
    """torch intra-op threads while the server draws a frame on the CPU (None: leave torch's setting).
    One: on a 2-core machine shared with other work, two threads made the projection 5-60x slower
    (every operation waits for a descheduled thread), and the query worker needs a core too."""
    still_cpu_threads: int | None = None
    """torch intra-op threads for the full-size frame after a camera stop (None: torch's own setting,
    every core). On an idle 2-core CPU two threads drew the 320x240 default room in 0.34 s against
    0.58 s with one, which decides whether the still frame arrives within half a second."""

    def still(self) -> RenderConfig:
        """This configuration for the full-size frame after a camera stop (``still_cpu_threads``)."""
        return replace(self, cpu_threads=self.still_cpu_threads)

    def raster(self):
        from realm.render import RasterConfig

        return RasterConfig(
            tile_size=self.cpu_tile_size,
            segment=self.cpu_segment,
            cpu_threads=self.cpu_threads,
            fast=self.cpu_fast_raster,
        )


# ---------------------------------------------------------------------------------------------- cameras


def frame_size(aspect: float, side: int) -> tuple[int, int]:
    """(width, height) with the longest side ``side`` and width / height = ``aspect``."""
    if aspect >= 1.0:
        return side, max(1, round(side / aspect))
    return max(1, round(side * aspect)), side


def camera_from_view(
    wxyz: np.ndarray, position: np.ndarray, fov_y: float, width: int, height: int
) -> Cameras:
    """One OpenCV pinhole camera from a browser camera (camera-to-world ``wxyz``, ``position``,
    vertical field of view ``fov_y`` in radians) for a ``width`` x ``height`` frame."""
    c2w = np.eye(4)
    c2w[:3, :3] = qvec_to_rotmat(wxyz)
    c2w[:3, 3] = np.asarray(position, np.float64)
    f = 0.5 * height / math.tan(0.5 * fov_y)
    return Cameras(
        world_to_cam=np.linalg.inv(c2w)[None],
        fx=np.asarray(f),
        fy=np.asarray(f),
        cx=np.asarray(0.5 * width),
        cy=np.asarray(0.5 * height),
        width=np.asarray(width),
        height=np.asarray(height),
        names=["viewer"],
    )


def view_of_camera(cameras: Cameras, i: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(wxyz, position, vertical fov in radians, aspect) of camera ``i``, for the browser."""
    c2w = cameras.cam_to_world[i]
    fov = 2.0 * math.atan(0.5 * float(cameras.height[i]) / float(cameras.fy[i]))
    return rotmat_to_qvec(c2w[:3, :3]), c2w[:3, 3].copy(), fov, float(cameras.width[i] / cameras.height[i])


def up_direction(cameras: Cameras) -> np.ndarray:
    """(3,) the scene's up: the mean of the training cameras' up axes (OpenCV -y), or +z without any."""
    if len(cameras) == 0:
        return np.array([0.0, 0.0, 1.0])
    up = -cameras.cam_to_world[:, :3, 1].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """One rendered frame."""

    image: np.ndarray
    """(H, W, 3) uint8 what the browser shows."""
    ids: np.ndarray | None
    """(H, W) int64 segment id per pixel (0 = none), when the frame computed it."""
    camera: Cameras
    """The camera it was drawn from."""
    seconds: float
    """Time the render took."""


@torch.no_grad()
def segment_map(
    scene: GaussianScene,
    camera: Cameras,
    segments: Tensor | None,
    *,
    field_features: Tensor | None = None,
    field=None,
    cfg: RenderConfig = RenderConfig(),
) -> np.ndarray | None:
    """(H, W) int64 segment id under each pixel (0 = none): the identity field's classified rendered
    features when a field is given, else the winning id of per-Gaussian ``segments``; None without
    either."""
    from realm.render import cpu_threads

    with cpu_threads(cfg.raster(), scene.device):
        return _segment_map(scene, camera, segments, field_features, field, cfg)


def _segment_map(scene, camera, segments, field_features, field, cfg) -> np.ndarray | None:
    from realm.render import render, render_id_map

    if field is not None and field_features is not None:
        out = render(
            scene,
            camera,
            features=field_features,
            rgb=False,
            depth="none",
            backend=cfg.backend,
            raster=cfg.raster(),
        )
        assert out.features is not None
        ids = field.pixel_ids(out.features[0], out.alpha[0, ..., 0], min_alpha=cfg.min_alpha)
        return ids.cpu().numpy()
    if segments is None:
        return None
    ids = render_id_map(
        scene,
        camera,
        segments,
        min_alpha=cfg.min_alpha,
        background=0,
        backend=cfg.backend,
        raster=cfg.raster(),
    )
    return ids[0].clamp_min(0).cpu().numpy()


@torch.no_grad()
def render_frame(
    scene: GaussianScene,
    camera: Cameras,
    *,
    mode: RenderMode = "selection",
    selection: Tensor | None = None,
    segments: Tensor | None = None,
    field_features: Tensor | None = None,
    field=None,
    cfg: RenderConfig = RenderConfig(),
) -> Frame:
    """Draw ``scene`` from ``camera`` (one camera) in ``mode``.

    ``selection``: (N,) bool selected Gaussians (tinted in 'selection' mode); ``segments``: (N,)
    per-Gaussian ids and ``field_features`` (N, D) with its ``field``: the identity map ('identity').
    """
    import time

    from realm.render import cpu_threads

    t0 = time.perf_counter()
    with cpu_threads(cfg.raster(), scene.device):
        return _render_frame(scene, camera, mode, selection, segments, field_features, field, cfg, t0)


def _render_frame(scene, camera, mode, selection, segments, field_features, field, cfg, t0) -> Frame:
    import time

    from realm.render import colorize_depth, colorize_ids, render

    dev = scene.device
    if len(scene) == 0:
        w, h = int(camera.width[0]), int(camera.height[0])
        img = np.tile((np.asarray(cfg.background) * 255).astype(np.uint8), (h, w, 1))
        return Frame(img, None, camera, time.perf_counter() - t0)
    if mode == "identity":
        ids = segment_map(scene, camera, segments, field_features=field_features, field=field, cfg=cfg)
        if ids is None:
            mode = "rgb"
        else:
            return Frame(colorize_ids(ids, background=0), ids, camera, time.perf_counter() - t0)
    tint = mode == "selection" and selection is not None and bool(selection.any())
    feats = selection.to(dev, scene.means.dtype)[:, None] if tint else None
    bg = torch.tensor(cfg.background, device=dev, dtype=scene.means.dtype)
    out = render(
        scene,
        camera,
        features=feats,
        rgb=mode != "depth",
        backgrounds=bg if mode != "depth" else None,
        depth="expected" if mode == "depth" else "none",
        backend=cfg.backend,
        raster=cfg.raster(),
    )
    alpha = out.alpha[0, ..., 0]
    if mode == "depth":
        assert out.depth is not None
        img = colorize_depth(out.depth[0], mask=(alpha >= cfg.min_alpha).cpu().numpy())
        return Frame(img, None, camera, time.perf_counter() - t0)
    assert out.colors is not None
    rgb = out.colors[0].clamp(0, 1)
    if tint:
        assert out.features is not None
        share = (out.features[0, ..., 0] / alpha.clamp_min(1e-6)).clamp(0, 1)  # selected share of the pixel
        on = ((share > 0.5) & (alpha >= cfg.min_alpha)).to(rgb.dtype)[..., None] * cfg.selection_alpha
        col = torch.tensor(cfg.selection_rgb, device=dev, dtype=rgb.dtype)
        rgb = rgb * (1 - on) + col * on
    img = (rgb * 255 + 0.5).to(torch.uint8).cpu().numpy()  # quantised on the device: 1/4 of the copy
    return Frame(img, None, camera, time.perf_counter() - t0)


def preview_index(scene: GaussianScene, k: int) -> Tensor | None:
    """(k,) int64 indices, in scene order, of the ``k`` Gaussians that cover the most screen (opacity
    times squared geometric-mean scale), for frames drawn while the camera moves; None when the scene
    has at most ``k`` Gaussians or ``k <= 0`` (draw them all)."""
    n = len(scene)
    if k <= 0 or n <= k:
        return None
    with torch.no_grad():
        cover = scene.opacities * torch.exp(scene.log_scales.mean(-1) * 2.0)
        return torch.sort(torch.topk(cover, k).indices).values


class StopDetector:
    """When a camera counts as stopped: no update for :attr:`delay` seconds, which follows the
    browser's message rate (``cfg.stop_gap_factor`` times a running mean of the recent intervals
    between camera messages, within [``cfg.still_after_s``, ``cfg.stop_max_s``])."""

    def __init__(self, cfg: RenderConfig = RenderConfig()):
        self.cfg = cfg
        self.gap: float | None = None
        """Running mean of the intervals between camera messages during motion (None: none yet)."""
        self.last: float | None = None

    def update(self, t: float) -> None:
        """Record a camera message at time ``t`` (seconds, monotonic)."""
        if self.last is not None and 0.0 <= t - self.last < self.cfg.stop_max_s:
            gap = t - self.last
            self.gap = gap if self.gap is None else 0.7 * self.gap + 0.3 * gap
        self.last = t

    @property
    def delay(self) -> float:
        lo = self.cfg.still_after_s
        if self.gap is None:
            return lo
        return min(max(lo, self.cfg.stop_gap_factor * self.gap), max(lo, self.cfg.stop_max_s))


class AdaptiveResolution:
    """Longest side of the frames drawn while the camera moves: render time grows with the pixel
    count, so after each moving frame the side is scaled by sqrt(budget / time taken) (smoothed),
    within [cfg.min_side, cfg.max_side]."""

    def __init__(self, cfg: RenderConfig = RenderConfig()):
        self.cfg = cfg
        self.side = float(max(cfg.min_side, cfg.max_side // 2))

    def moving_side(self, full_side: int) -> int:
        return int(min(full_side, max(self.cfg.min_side, round(self.side))))

    def update(self, side: int, seconds: float) -> None:
        """Record that a frame of longest side ``side`` took ``seconds``."""
        if seconds <= 0:
            return
        ideal = side * math.sqrt(self.cfg.frame_budget_s / seconds)
        self.side = min(
            float(self.cfg.max_side), max(float(self.cfg.min_side), 0.5 * self.side + 0.5 * ideal)
        )
