"""Optimisation-based restyling: fit the target's SH (only) so its renders match 2D-edited images."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from realm.edit._appearance import as_float_image, with_target_sh
from realm.edit._color import ColorStats, lab_stats, lab_to_srgb, srgb_to_lab, transfer_lab_stats
from realm.edit._result import EditResult, base_record, check_mask, config_dict
from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene


@runtime_checkable
class ImageEditor(Protocol):
    """A 2D editor: returns an edited copy of ``image`` (H, W, 3) float in [0, 1]; only pixels inside
    ``mask`` (H, W) bool are meant to change."""

    name: str

    def edit(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ClassicalEditorConfig:
    """The built-in 2D editor: colour-statistics transfer to a palette, then texture flattening."""

    strength: float = 1.0
    """Blend between the original (0) and fully transferred (1) Lab colours inside the mask."""
    min_std: float = 2.0
    """Floor (Lab units) on the masked region's own std in the transfer."""
    palette_std: float = 6.0
    """With a single palette colour: the L* std the result keeps (a, b std become a third of it)."""
    smooth_radius: int = 2
    """Half-size (pixels) of the bilateral filter window used to flatten texture; 0 disables it."""
    smooth_sigma_space: float = 2.0
    """Spatial std (pixels) of the bilateral filter."""
    smooth_sigma_color: float = 0.1
    """Colour std (sRGB units) of the bilateral filter."""
    smooth_iterations: int = 1
    """How many times the bilateral filter is applied."""


class ClassicalImageEditor:
    """Colour transfer (CIELAB mean/std) of the masked pixels to a reference image's statistics or to a
    single target colour, followed by masked bilateral smoothing (flattens texture, keeps edges)."""

    name = "classical"

    def __init__(
        self,
        *,
        reference: Any | None = None,
        rgb: tuple[float, float, float] | None = None,
        cfg: ClassicalEditorConfig = ClassicalEditorConfig(),
    ):
        if (reference is None) == (rgb is None):
            raise ConfigError("the classical editor needs exactly one of a reference image or an rgb colour")
        self.cfg = cfg
        if reference is not None:
            ref = as_float_image(reference, what="reference image").reshape(-1, 3)
            self.target = lab_stats(srgb_to_lab(torch.from_numpy(ref).double()))
        else:
            mean = srgb_to_lab(torch.tensor(rgb, dtype=torch.float64))
            std = torch.tensor(
                [cfg.palette_std, cfg.palette_std / 3, cfg.palette_std / 3], dtype=torch.float64
            )
            self.target = ColorStats(mean=mean, std=std)

    def edit(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        img = as_float_image(image)
        mask = np.asarray(mask, bool)
        assert mask.shape == img.shape[:2], (mask.shape, img.shape)
        out = img.copy()
        if not mask.any():
            return out
        lab = srgb_to_lab(torch.from_numpy(img[mask]).double())
        new = transfer_lab_stats(lab, lab_stats(lab), self.target, min_std=self.cfg.min_std)
        new = (1 - self.cfg.strength) * lab + self.cfg.strength * new
        out[mask] = lab_to_srgb(new).clamp(0, 1).numpy().astype(np.float32)
        for _ in range(self.cfg.smooth_iterations if self.cfg.smooth_radius > 0 else 0):
            out = masked_bilateral(
                out,
                mask,
                radius=self.cfg.smooth_radius,
                sigma_space=self.cfg.smooth_sigma_space,
                sigma_color=self.cfg.smooth_sigma_color,
            )
        return out


def masked_bilateral(
    image: np.ndarray, mask: np.ndarray, *, radius: int, sigma_space: float, sigma_color: float
) -> np.ndarray:
    """Bilateral filter of ``image`` (H, W, 3) float that only changes, and only averages over, pixels
    inside ``mask`` (H, W) bool."""
    h, w, _ = image.shape
    pad = radius
    img = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    msk = np.pad(mask, pad, mode="constant")
    acc = np.zeros_like(image, dtype=np.float64)
    wsum = np.zeros((h, w), dtype=np.float64)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            nb = img[pad + dy : pad + dy + h, pad + dx : pad + dx + w]
            nm = msk[pad + dy : pad + dy + h, pad + dx : pad + dx + w]
            wc = np.exp(-((nb - image) ** 2).sum(-1) / (2 * sigma_color**2))
            wgt = np.exp(-(dx * dx + dy * dy) / (2 * sigma_space**2)) * wc * nm
            acc += wgt[..., None] * nb
            wsum += wgt
    out = image.copy()
    sel = mask & (wsum > 0)
    out[sel] = (acc[sel] / wsum[sel, None]).astype(image.dtype)
    return out


@dataclass(frozen=True)
class StyleOptConfig:
    """Adam fit of the target's SH to 2D-edited renders."""

    steps: int = 200
    """Optimisation steps."""
    lr: float = 0.05
    """Adam learning rate on the SH coefficients (a DC step of 0.05 moves the colour by ~0.014)."""
    num_views: int = 4
    """How many of the given cameras are used."""
    view_selection: Literal["coverage", "even"] = "coverage"
    """'coverage': the cameras where the target covers the most pixels; 'even': evenly spaced cameras."""
    probe_resolution: int = 48
    """Longest side (pixels) of the low-resolution renders that measure coverage."""
    views_per_step: int = 2
    """Views rendered per step (cycled deterministically)."""
    resolution: int = 128
    """Longest image side (pixels) the views are rendered at."""
    footprint_threshold: float = 0.3
    """A pixel is in the target's footprint when the target's blend weight there exceeds this."""
    min_footprint_pixels: int = 16
    """Views where the target's footprint has fewer pixels are dropped."""
    optimize_rest: bool = True
    """Also fit view-dependent SH (degree >= 1); False fits only the DC colour."""
    progress: bool = True
    """Show a progress bar."""


def pick_views(cameras: Cameras, num_views: int, resolution: int) -> Cameras:
    """``num_views`` evenly spaced cameras, resized so the longest side is ``resolution`` pixels (the
    first camera's aspect ratio; all views share one size)."""
    if len(cameras) == 0:
        raise ConfigError("no cameras to render")
    n = max(1, min(num_views, len(cameras)))
    idx = np.unique(np.linspace(0, len(cameras) - 1, n).round().astype(int))
    cams = cameras[idx]
    w0, h0 = int(cams.width[0]), int(cams.height[0])
    s = resolution / max(w0, h0)
    return cams.resized_to(max(1, round(w0 * s)), max(1, round(h0 * s)))


def views_covering(
    scene: GaussianScene,
    mask: Tensor,
    cameras: Cameras,
    k: int,
    *,
    probe_resolution: int,
    batch: int = 8,
    **render_kw: Any,
) -> Cameras:
    """The ``k`` cameras (in their original order) where the target's blend weight sums highest, measured
    on renders whose longest side is ``probe_resolution`` pixels."""
    probe = pick_views(cameras, len(cameras), probe_resolution)
    cover = torch.cat(
        [
            target_weight(scene, mask, probe[i : i + batch], **render_kw).sum((1, 2)).cpu()
            for i in range(0, len(probe), batch)
        ]
    )
    idx = np.sort(torch.argsort(cover, descending=True)[: max(1, k)].numpy())
    return cameras[idx]


def target_weight(scene: GaussianScene, mask: Tensor, cameras: Cameras, **render_kw: Any) -> Tensor:
    """(C, H, W) blend weight of the target in the full scene's renders (occlusion-aware footprint)."""
    from realm.render import render

    feat = mask.to(scene.means.dtype)[:, None]
    with torch.no_grad():
        out = render(scene, cameras, features=feat, rgb=False, depth="none", **render_kw)
    assert out.features is not None
    return out.features[..., 0]


def optimize_style(
    scene: GaussianScene,
    mask: Tensor,
    cameras: Cameras,
    editor: ImageEditor,
    *,
    cfg: StyleOptConfig = StyleOptConfig(),
    render_kw: dict[str, Any] | None = None,
) -> EditResult:
    """Render the views, edit each with ``editor`` inside the target's footprint, then fit ONLY the
    target's SH with Adam (a separate tensor for the target rows, scattered into a frozen copy of the
    scene each step) to the edited images; the loss is restricted to the footprint."""
    from realm.render import render

    t0 = time.perf_counter()
    mask = check_mask(scene, mask)
    kw = dict(render_kw or {})
    frozen = scene.detached()
    if cfg.view_selection == "coverage" and len(cameras) > cfg.num_views:
        cameras = views_covering(
            frozen, mask, cameras, cfg.num_views, probe_resolution=cfg.probe_resolution, **kw
        )
    cams = pick_views(cameras, cfg.num_views, cfg.resolution)
    with torch.no_grad():
        colors = render(frozen, cams, depth="none", **kw).colors
        assert colors is not None
        before = colors.clamp(0, 1)  # (C, H, W, 3)
    weight = target_weight(frozen, mask, cams, **kw)
    foot = weight > cfg.footprint_threshold  # (C, H, W)
    seen = (foot.sum((1, 2)) >= cfg.min_footprint_pixels).cpu().numpy()
    if not seen.any():
        raise ConfigError(
            f"the target covers fewer than {cfg.min_footprint_pixels} pixels in every chosen view; pick other cameras"
        )
    keep = torch.from_numpy(seen).to(before.device)
    cams, before, foot = cams[np.flatnonzero(seen)], before[keep], foot[keep]
    goals = []
    for c in range(len(cams)):
        edited = editor.edit(before[c].cpu().numpy(), foot[c].cpu().numpy())
        goals.append(torch.as_tensor(np.asarray(edited, np.float32)).to(before))
    goal = torch.stack(goals)
    t_edit = time.perf_counter()

    idx = torch.nonzero(mask).squeeze(1)
    init = frozen.sh[idx].clone()
    dc = init[:, :1].clone().requires_grad_(True)
    rest = init[:, 1:].clone().requires_grad_(cfg.optimize_rest)
    params = [dc] + ([rest] if cfg.optimize_rest and rest.shape[1] > 0 else [])
    opt = torch.optim.Adam(params, lr=cfg.lr)
    wmask = foot.to(before.dtype)[..., None]  # (C, H, W, 1)
    n_views = len(cams)
    per = max(1, min(cfg.views_per_step, n_views))
    losses: list[float] = []

    def loss_of(views: np.ndarray) -> Tensor:
        target_sh = torch.cat([dc, rest], 1)
        sh = frozen.sh.index_put((idx,), target_sh)  # out of place: only target rows carry gradients
        out = render(frozen.replace(sh=sh), cams[views], depth="none", **kw).colors
        assert out is not None
        wm = wmask[views]
        return (((out - goal[views]) ** 2) * wm).sum() / (wm.sum() * 3).clamp_min(1)

    from realm._progress import Progress

    with Progress(disable=not cfg.progress, transient=True) as bar:
        task = bar.add_task("restyling", total=cfg.steps)
        for step in range(cfg.steps):
            views = (np.arange(per) + step * per) % n_views
            opt.zero_grad(set_to_none=True)
            loss = loss_of(views)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            bar.update(task, advance=1, description=f"restyling (loss {losses[-1]:.4f})")
    with torch.no_grad():
        final = float(loss_of(np.arange(n_views)))
        new_rows = torch.cat([dc, rest], 1).detach()
    record = base_record("style", scene, mask)
    record.update(
        parameters={
            "mode": "optimize",
            "editor": getattr(editor, "name", type(editor).__name__),
            "editor_cfg": config_dict(editor.cfg) if hasattr(editor, "cfg") else None,
            "cfg": config_dict(cfg),
            "views": list(cams.names),
            "image_size": [int(cams.width[0]), int(cams.height[0])],
        },
        footprint_pixels=int(foot.sum()),
        loss_first=losses[0] if losses else None,
        loss_last=losses[-1] if losses else None,
        loss_final_all_views=final,
        timings_s={"edit_2d": t_edit - t0, "optimize": time.perf_counter() - t_edit},
    )
    return with_target_sh(scene, mask, new_rows, record, t0)
