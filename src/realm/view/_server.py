"""The viewer's server: loads the scene (and optionally the identity field and the query agent), runs
one render loop per browser tab and answers the panels. A failing request never stops it."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._util import resolve_device
from realm.errors import ConfigError
from realm.view._render import (
    AdaptiveResolution,
    Frame,
    RenderConfig,
    RenderMode,
    StopDetector,
    camera_from_view,
    frame_size,
    preview_index,
    render_frame,
    segment_map,
)
from realm.view._state import ViewerState


@dataclass(frozen=True)
class ViewerConfig:
    """Where the viewer listens and writes."""

    host: str = "127.0.0.1"
    """Interface to bind (127.0.0.1: this machine only)."""
    port: int = 8080
    """TCP port (0: any free port)."""
    out: Path = Path("view_out")
    """Folder for saved edits and exported selections (never the scene folder)."""
    max_frustums: int = 200
    """Training cameras drawn as frustums (evenly spaced when there are more)."""
    frustum_scale: float = 0.05
    """Frustum size as a fraction of the scene's extent (camera centres' bounding box diagonal)."""
    frustum_line_px: float = 1.5
    """Line width of the frustums on screen (pixels)."""
    save_views: int = 3
    """Views in the before/after picture written with a saved edit."""
    save_resolution: int = 256
    """Longest side of each view of that picture."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """How frames are drawn."""


class ClientRenderer(threading.Thread):
    """Render loop of one browser tab: redraws when its camera or the viewer's state changes, at an
    adaptive resolution while the camera moves and at full size once it has stopped.

    After a camera message the loop waits for the stop delay (:class:`StopDetector`): another message
    within it means the camera moves (a moving frame of the newest view at once), none means it has
    stopped (the full-size frame). So the last message of a drag is followed by the full-size frame
    alone, not by a moving frame first."""

    def __init__(self, viewer: Viewer, client: Any):
        super().__init__(daemon=True, name=f"realm-view-render-{client.client_id}")
        self.viewer, self.client = viewer, client
        self.cfg = viewer.cfg.render
        self.adaptive = AdaptiveResolution(self.cfg)
        self.stop = StopDetector(self.cfg)
        self.mode: RenderMode = "selection"
        self.wake = threading.Event()
        self.stopped = threading.Event()
        self.last_camera_update = 0.0
        self.last_frame: Frame | None = None
        self.log: list[tuple[float, int, bool, int]] = []
        """(time.monotonic() when sent, longest side, moving, state version) per frame sent, last 256."""
        self._drawn: tuple | None = None
        client.camera.on_update(lambda _cam: self.poke(camera=True))

    def poke(self, *, camera: bool = False) -> None:
        if camera:
            t = time.monotonic()
            self.stop.update(t)
            self.last_camera_update = t
        self.wake.set()

    def _view(self) -> tuple | None:
        cam = self.client.camera
        try:
            w, h = int(cam.image_width), int(cam.image_height)
            return (tuple(cam.wxyz), tuple(cam.position), float(cam.fov), w, h)
        except AssertionError:  # no camera message from the browser yet
            return None

    def _camera_stopped(self) -> bool:
        """Wait until the camera has had no message for the stop delay: True, or False as soon as
        another message comes (the camera is moving)."""
        u = self.last_camera_update
        while not self.stopped.is_set():
            left = u + self.stop.delay - time.monotonic()
            if left <= 0:
                return True
            self.wake.wait(left)
            self.wake.clear()
            if self.last_camera_update != u:
                return False
        return True

    def run(self) -> None:
        while not self.stopped.is_set():
            timeout = self.cfg.stop_max_s
            if self._drawn is not None and self._drawn[5]:
                # after a moving frame the camera has stopped once the stop delay has passed since its
                # last message: wait that long for another (not stop_max_s, which delayed the full frame)
                timeout = max(0.0, self.last_camera_update + self.stop.delay - time.monotonic())
            self.wake.wait(timeout=timeout)
            self.wake.clear()
            moving = False
            if time.monotonic() - self.last_camera_update < self.stop.delay:
                moving = not self._camera_stopped()
            view = self._view()
            if view is None or view[3] <= 0 or view[4] <= 0:
                continue
            full = min(self.cfg.max_side, max(view[3], view[4]))
            side = self.adaptive.moving_side(full) if moving else full
            key = (view[:3], view[3] / view[4], self.viewer.state.version, self.mode, side, moving)
            if key == self._drawn:
                continue
            try:
                w, h = frame_size(view[3] / view[4], side)
                cam = camera_from_view(view[0], view[1], view[2], w, h)
                frame = self.viewer.draw(cam, self.mode, moving=moving)
                self.client.scene.set_background_image(
                    frame.image, format="jpeg", jpeg_quality=self.cfg.jpeg_quality
                )
            except Exception as e:  # a bad frame must not end the loop
                self.viewer.report(e, client=self.client)
                self._drawn = key
                continue
            if moving:
                self.adaptive.update(side, frame.seconds)
            self.last_frame, self._drawn = frame, key
            self.log = [*self.log[-255:], (time.monotonic(), side, moving, key[2])]


class Viewer:
    """A running ``realm view`` server.

    Args:
        path: scene folder or 3DGS PLY.
        field: identity field folder (enables the identity render mode, segment clicks and queries).
        mllm: grounder spec for queries (sim[:...], http(s)://..., qwen:DIR); None: no queries.
        model, sam, api_key_env: as for ``realm query``.
        cfg: server options.
        query_cfg: the agent's :class:`realm.agent.QueryConfig` (None: its defaults).
        device, backend: torch device and render backend.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        field: str | Path | None = None,
        mllm: str | None = None,
        model: str | None = None,
        sam: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        cfg: ViewerConfig = ViewerConfig(),
        query_cfg: Any = None,
        device: str = "auto",
        backend: str = "auto",
    ):
        import viser

        from realm.edit import make_recolour_parser
        from realm.field import IdentityField
        from realm.scene import load_scene

        loaded = load_scene(path, require_cameras=False)
        if loaded.gaussians is None:
            raise ConfigError(f"{path}: holds no 3DGS PLY to view")
        self.root = Path(loaded.root).resolve()
        out = Path(cfg.out).resolve()
        if out == self.root or self.root in out.parents:
            raise ConfigError(
                f"--out {cfg.out} is inside the scene folder {self.root}; the viewer never writes there"
            )
        if cfg.render.backend != backend and backend != "auto":
            cfg = ViewerConfig(
                **{**cfg.__dict__, "render": RenderConfig(**{**cfg.render.__dict__, "backend": backend})}
            )
        self.cfg = cfg
        self.device = resolve_device(device)
        self.scene = loaded.gaussians.to(self.device)
        self.cameras = loaded.cameras
        self.field = None
        segments = None
        if field is not None:
            self.field = IdentityField.load(field, device=self.device)
            self.field.check_scene(self.scene, source=field)
            with torch.no_grad():
                segments = self.field.gaussian_labels().cpu()
        elif "instance_id" in self.scene.attributes:
            segments = torch.as_tensor(self.scene.attributes["instance_id"]).reshape(len(self.scene), -1)[
                :, 0
            ]
        parser_spec = mllm if mllm is not None and mllm.startswith(("http://", "https://")) else None
        self.state = ViewerState(
            self.scene, segments, parser=make_recolour_parser(parser_spec, api_key_env=api_key_env)
        )
        self.agent_specs: dict[str, Any] | None = None
        if field is not None and mllm is not None:
            self.agent_specs = dict(
                path=path, field=field, mllm=mllm, model=model, sam=sam, api_key_env=api_key_env,
                device=str(self.device), backend=backend,
            )  # fmt: skip
            if query_cfg is not None:
                self.agent_specs["cfg"] = query_cfg
        self._agent: Any = None
        self._agent_lock = threading.Lock()
        self._moving_cache: tuple | None = None
        from realm.render import resolve_backend

        self._thin_moving = resolve_backend(cfg.render.backend, self.device) == "torch"
        """Moving frames draw fewer Gaussians with the PyTorch backend only (gsplat draws them all fast)."""
        self.renderers: dict[int, ClientRenderer] = {}
        self.server = viser.ViserServer(host=cfg.host, port=cfg.port, label="realm view", verbose=False)
        from realm.view._gui import build_gui

        self.gui = build_gui(self)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    # ------------------------------------------------------------------ server
    @property
    def url(self) -> str:
        return f"http://{self.cfg.host}:{self.server.get_port()}"

    def _connect(self, client: Any) -> None:
        r = ClientRenderer(self, client)
        self.renderers[client.client_id] = r
        self.gui.on_connect(client)
        r.start()

    def _disconnect(self, client: Any) -> None:
        r = self.renderers.pop(client.client_id, None)
        if r is not None:
            r.stopped.set()
            r.wake.set()

    def redraw(self) -> None:
        for r in list(self.renderers.values()):
            r.poke()

    def close(self) -> None:
        for r in list(self.renderers.values()):
            r.stopped.set()
            r.wake.set()
        self.server.stop()

    def report(self, error: BaseException, *, client: Any = None) -> None:
        """Show an error in the panel (never raise)."""
        self.gui.show_error(error, client=client)

    # ------------------------------------------------------------------ drawing and picking
    def _display(self):
        scene, sel, segs = self.state.display()
        feats = None
        if self.field is not None:
            prev = self.state.preview
            feats = (
                self.field.features
                if prev is None
                else self.field.features[prev.source_index.to(self.device)]
            )
        return scene, sel, segs, feats

    def _moving(self, scene, sel, segs, feats):
        """The display thinned to the ``render.moving_gaussians`` that cover the most screen (cached
        per displayed scene: the original or the edit preview), for frames drawn while the camera moves."""
        cached = self._moving_cache
        if cached is None or cached[0] is not scene:
            idx = preview_index(scene, self.cfg.render.moving_gaussians)
            sub = scene if idx is None else scene.subset(idx.to(scene.device))
            cached = self._moving_cache = (scene, idx, sub)
        _, idx, sub = cached
        if idx is None:
            return scene, sel, segs, feats

        def pick(t):
            return None if t is None else t[idx.to(t.device)]

        return sub, pick(sel), pick(segs), pick(feats)

    def draw(self, camera, mode: RenderMode, *, moving: bool = False) -> Frame:
        """One frame of the current display from ``camera``; ``moving``: a frame drawn while the camera
        moves (at most ``render.moving_gaussians`` Gaussians with the PyTorch backend)."""
        scene, sel, segs, feats = self._display()
        if moving and self._thin_moving:
            scene, sel, segs, feats = self._moving(scene, sel, segs, feats)
        return render_frame(
            scene, camera, mode=mode, selection=sel, segments=segs, field_features=feats, field=self.field,
            cfg=self.cfg.render if moving else self.cfg.render.still(),
        )  # fmt: skip

    def pick(self, camera, uv: tuple[float, float]) -> int:
        """Segment id (0 = none) under the normalised screen position ``uv`` (0..1, x right, y down)."""
        scene, _sel, segs, feats = self._display()
        ids = segment_map(scene, camera, segs, field_features=feats, field=self.field, cfg=self.cfg.render)
        if ids is None:
            raise ConfigError(
                "clicking selects segments, and this scene has neither a field nor instance ids"
            )
        h, w = ids.shape
        x = min(w - 1, max(0, int(uv[0] * w)))
        y = min(h - 1, max(0, int(uv[1] * h)))
        return int(ids[y, x])

    def box_mask(self, camera, lo: tuple[float, float], hi: tuple[float, float]) -> torch.Tensor:
        """(N,) bool over the original scene: Gaussians whose centres project inside the screen box
        ``lo``-``hi`` (normalised 0..1) and lie in front of the camera."""
        from realm.render import project_means

        w, h = int(camera.width[0]), int(camera.height[0])
        with torch.no_grad():
            uv, z = project_means(self.scene, camera)
        uv, z = uv[0].cpu(), z[0].cpu()
        x0, x1 = sorted((lo[0] * w, hi[0] * w))
        y0, y1 = sorted((lo[1] * h, hi[1] * h))
        inside = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1) & (z > 0)
        prev = self.state.preview
        if prev is not None:  # only the Gaussians still present in the preview
            alive = torch.zeros(len(self.scene), dtype=torch.bool)
            alive[prev.source_index] = True
            inside &= alive
        return inside

    # ------------------------------------------------------------------ queries
    def agent(self):
        """The query agent, opened on first use (ConfigError without --field and --mllm)."""
        if self.agent_specs is None:
            raise ConfigError("queries need --field FIELD and --mllm SPEC (picking and editing work without)")
        with self._agent_lock:
            if self._agent is None:
                from realm.view._query import open_agent

                specs = dict(self.agent_specs)
                self._agent = open_agent(specs.pop("path"), specs.pop("field"), **specs)
            return self._agent

    def warm_up(self) -> None:
        """Open the agent in the background so the first query does not wait for it."""
        if self.agent_specs is None:
            return

        def _open() -> None:
            try:
                self.agent()
            except Exception as e:
                self.report(e)

        threading.Thread(target=_open, daemon=True, name="realm-view-agent").start()

    def output_path(self, stem: str, suffix: str = "") -> Path:
        """A new path ``OUT/stem_NNN{suffix}`` that does not exist yet."""
        out = Path(self.cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        for i in range(1, 100000):
            p = out / f"{stem}_{i:03d}{suffix}"
            if not p.exists():
                return p
        raise ConfigError(f"{out} holds too many {stem}_NNN outputs")


def centres_extent(cameras, scene) -> float:
    """Bounding-box diagonal of the camera centres (or of the scene's Gaussians without cameras)."""
    pts = cameras.centers if len(cameras) else scene.means.detach().cpu().numpy()
    return float(np.linalg.norm(pts.max(0) - pts.min(0))) or 1.0
