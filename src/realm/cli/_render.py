"""``realm render PATH --view I --out FILE.png``: render one view of a scene to a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from realm._limits import check_camera_size, load_npy
from realm._util import resolve_device
from realm.errors import ConfigError, SceneFormatError
from realm.scene import Cameras, GaussianScene

ALPHA_MASK = 0.5
"""Pixels whose accumulated opacity is below this are background in feature/id/depth pictures."""


def pick_view(cameras: Cameras, view: str) -> int:
    """Camera index from ``view``: an integer index (negative counts from the end) or a camera name
    (exact, or the file stem of the name)."""
    n = len(cameras)
    try:
        i = int(view)
    except ValueError:
        names = list(cameras.names)
        if view in names:
            return names.index(view)
        stems = [Path(s).stem for s in names]
        if view in stems:
            return stems.index(view)
        raise ConfigError(f"--view {view!r} is neither an index in 0..{n - 1} nor a camera name") from None
    if not -n <= i < n:
        raise ConfigError(f"--view {i} is out of range: the scene has {n} cameras")
    return i % n


def per_gaussian_values(scene: GaussianScene, name: str) -> torch.Tensor:
    """The per-Gaussian tensor called ``name``: an attribute, the columns ``name_0, name_1, ...`` of a
    PLY-flattened attribute stacked to (N, D), or a ``.npy``/``.pt`` file holding (N,) or (N, D)."""
    n = scene.num_gaussians
    if name in scene.attributes:
        return scene.attributes[name]
    cols: list[torch.Tensor] = []
    while f"{name}_{len(cols)}" in scene.attributes:
        cols.append(scene.attributes[f"{name}_{len(cols)}"])
    if cols:
        return torch.stack(cols, dim=1)
    p = Path(name)
    if p.suffix in (".npy", ".pt") and p.is_file():
        if p.suffix == ".npy":
            a = load_npy(p)
            if a.dtype.kind not in "biuf":
                raise SceneFormatError(p, f"holds {a.dtype} values, not numbers")
            value = torch.from_numpy(np.array(a))
        else:
            try:
                value = torch.load(p, map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001 - any unpickling failure is a format problem
                raise SceneFormatError(p, f"unreadable tensor file ({type(e).__name__})") from None
        if not isinstance(value, torch.Tensor) or value.shape[0] != n:
            raise ConfigError(f"{p}: expected a tensor with {n} rows (one per Gaussian)")
        return value.to(scene.device)
    have = ", ".join(sorted(scene.attributes)) or "none"
    raise ConfigError(f"--features {name!r} is not a per-Gaussian attribute of the scene (has: {have})")


def render_picture(
    scene: GaussianScene,
    camera: Cameras,
    *,
    features: str | None = None,
    show: str = "rgb",
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    sh_degree: int | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 picture of one camera: RGB, depth, alpha, or a per-Gaussian attribute in
    false colour (integer ids via :func:`colorize_ids`, float features via :func:`colorize_features`)."""
    from realm.render import colorize_depth, colorize_features, colorize_ids, render
    from realm.render._maps import render_id_map

    if features is not None:
        attr = per_gaussian_values(scene, features)
        if not attr.is_floating_point():
            ids = render_id_map(scene, camera, attr.reshape(-1), min_alpha=ALPHA_MASK, backend=backend)
            return colorize_ids(ids[0])
        feat = attr.reshape(attr.shape[0], -1).float()
        out = render(scene, camera, features=feat, rgb=False, depth="none", backend=backend)
        assert out.features is not None
        return colorize_features(out.features[0], mask=out.alpha[0, ..., 0] > ALPHA_MASK)
    if show == "depth":
        out = render(scene, camera, rgb=False, depth="expected", backend=backend)
        assert out.depth is not None
        return colorize_depth(out.depth[0], mask=out.alpha[0, ..., 0] > ALPHA_MASK)
    if show == "alpha":
        out = render(scene, camera, rgb=False, depth="none", backend=backend)
        a = (out.alpha[0, ..., 0].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        return np.repeat(a[..., None], 3, axis=-1)
    bg = torch.tensor(background, dtype=torch.float32)
    out = render(scene, camera, backgrounds=bg, sh_degree=sh_degree, depth="none", backend=backend)
    assert out.colors is not None
    return (out.colors[0].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def render_cmd(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    view: str = "0",
    out: Path = Path("render.png"),
    scale: float = 1.0,
    show: Literal["rgb", "depth", "alpha"] = "rgb",
    features: str | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    sh_degree: int | None = None,
    backend: Literal["auto", "torch", "gsplat"] = "auto",
    device: str = "auto",
) -> int:
    """Render one view of the 3DGS scene at PATH to a PNG.

    Args:
        path: scene path (folder with a 3DGS PLY and cameras, or a PLY beside its cameras).
        view: camera index, or camera name (image file name or its stem).
        out: output PNG.
        scale: resolution factor applied to the camera (0.5 = half size).
        show: what to draw when --features is not given: colour, expected depth, or opacity.
        features: a per-Gaussian attribute to show in false colour instead (e.g. 'instance_id': integer
            ids get a colour table; float features with more than 3 channels are PCA-projected). Columns
            'NAME_0', 'NAME_1', ... are stacked; a .npy/.pt file of (N,) or (N, D) also works.
        background: RGB background in [0, 1] behind the colour image.
        sh_degree: SH degree to use (default: the scene's).
        backend: renderer backend.
        device: 'auto', 'cpu' or 'cuda[:i]'.
    """
    from realm.scene import load_scene

    if not scale > 0:
        raise ConfigError(f"--scale must be > 0, got {scale}")
    loaded = load_scene(path)
    if loaded.gaussians is None:
        raise ConfigError(f"{path}: holds cameras but no 3DGS model to render")
    dev = resolve_device(device)
    scene = loaded.gaussians.to(dev)
    i = pick_view(loaded.cameras, view)
    cam = loaded.cameras[i]
    if scale != 1.0:
        cam = cam.scaled(scale)
        check_camera_size(f"--scale {scale:g}", int(cam.width[0]), int(cam.height[0]), "scaled camera")
    image = render_picture(
        scene, cam, features=features, show=show, background=background, backend=backend, sh_degree=sh_degree
    )
    from realm._io import write_png

    write_png(out, image)
    h, w = image.shape[:2]
    print(f"wrote {out} ({w}x{h}, view {i} '{cam.names[0]}', {scene.num_gaussians} Gaussians)")
    return 0
