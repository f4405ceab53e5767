"""Replacement: put another object (a 3DGS asset) where the target was, fitted to its box."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from realm.edit._geometry import (
    OrientedBox,
    oriented_box,
    parse_up_axis,
    rotate_sh,
    transform_gaussians_affine,
    transform_gaussians_rigid_scale,
)
from realm.edit._result import EditResult, base_record, check_mask, config_dict, scene_sha256
from realm.errors import ConfigError
from realm.scene import GaussianScene


@dataclass(frozen=True)
class ReplaceConfig:
    """How an asset is fitted to the target's oriented box."""

    keep_proportions: bool = True
    """Scale the asset uniformly (True) or stretch it per axis to the target's box exactly (False)."""
    uniform_fit: Literal["min", "max", "volume", "height"] = "min"
    """With ``keep_proportions``: which uniform scale -- 'min' fits inside the target's box, 'max'
    covers it, 'volume' matches the box volume, 'height' matches the height."""
    up_axis: str = "+z"
    """World up of the scene: +x -x +y -y +z -z."""
    asset_up_axis: str | None = None
    """Up axis of the asset in its own frame; None = same as ``up_axis``."""
    box_percentile: float = 2.0
    """Box extents span this .. (100 - this) percentiles of the Gaussian centres along each axis."""
    weight_by_opacity: bool = True
    """Weight the PCA that finds the boxes' yaw by each Gaussian's opacity."""
    yaw_offset_deg: float = 0.0
    """Extra rotation of the fitted asset about the up axis through its bottom centre (degrees)."""
    sh_mode: Literal["rotate", "dc_only"] = "rotate"
    """'rotate' rotates every SH band with the asset; 'dc_only' drops view-dependent colour to zero."""
    inherit_attributes: tuple[str, ...] = ("instance_id",)
    """Per-Gaussian attributes the asset takes from the target (its typical value) instead of keeping its
    own: the new object takes the target's place, so it keeps the target's instance id."""


def _box(scene: GaussianScene, up: np.ndarray, cfg: ReplaceConfig) -> OrientedBox:
    w = scene.opacities.detach().cpu().double().numpy() if cfg.weight_by_opacity else None
    return oriented_box(
        scene.means.detach().cpu().double().numpy(), up, weights=w, percentile=cfg.box_percentile
    )


def _box_json(b: OrientedBox) -> dict[str, Any]:
    return {"center": b.center.tolist(), "axes": b.axes.tolist(), "extents": b.extents.tolist()}


def _fit_attributes(
    asset: GaussianScene, scene: GaussianScene, mask: Tensor, inherit: tuple[str, ...]
) -> dict[str, Tensor]:
    """Give the asset exactly the scene's attribute names: kept where the asset has a same-shaped one
    (unless named in ``inherit``), else the target's typical value (mode for integer/bool attributes,
    mean for floats)."""
    out: dict[str, Tensor] = {}
    m = len(asset)
    for name, value in scene.attributes.items():
        a = asset.attributes.get(name)
        if a is not None and a.shape[1:] == value.shape[1:] and name not in inherit:
            out[name] = a.to(device=value.device, dtype=value.dtype)
            continue
        rows = value[mask]
        if value.dtype.is_floating_point:
            fill = rows.mean(0)
        else:
            flat = rows.reshape(rows.shape[0], -1).long()
            fill = torch.mode(flat, dim=0).values.reshape(value.shape[1:]).to(value.dtype)
        out[name] = fill.expand(m, *value.shape[1:]).clone()
    return out


def fit_asset(
    asset: GaussianScene, target_box: OrientedBox, asset_box: OrientedBox, cfg: ReplaceConfig
) -> tuple[GaussianScene, dict[str, Any]]:
    """Move/rotate/scale the asset so its box sits on the target's: bottom-centre on bottom-centre,
    up on up, major horizontal axis on major axis (then ``yaw_offset_deg``), scaled per ``cfg``."""
    ratios = target_box.extents / asset_box.extents  # (3,) along (major, minor, up)
    yaw = math.radians(cfg.yaw_offset_deg)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]])
    rot = target_box.axes @ rz @ asset_box.axes.T  # proper rotation asset world -> scene world
    b_a, b_t = asset_box.bottom_center, target_box.bottom_center
    dt = torch.float64
    if cfg.keep_proportions:
        s = {
            "min": ratios.min(),
            "max": ratios.max(),
            "volume": float(np.prod(ratios)) ** (1 / 3),
            "height": ratios[2],
        }[cfg.uniform_fit]
        scale = [float(s)] * 3
        means, quats, log_scales = transform_gaussians_rigid_scale(
            asset.means.to(dt),
            asset.quats.to(dt),
            asset.log_scales.to(dt),
            torch.tensor(rot, dtype=dt),
            torch.tensor(b_t - s * rot @ b_a, dtype=dt),
            float(s),
        )
    else:
        scale = ratios.tolist()
        lin = target_box.axes @ rz @ np.diag(ratios) @ asset_box.axes.T
        means, quats, log_scales = transform_gaussians_affine(
            asset.means.to(dt),
            asset.quats.to(dt),
            asset.log_scales.to(dt),
            torch.tensor(lin, dtype=dt),
            torch.tensor(b_t - lin @ b_a, dtype=dt),
        )
    if cfg.sh_mode == "rotate":
        sh = rotate_sh(asset.sh.to(dt), torch.tensor(rot, dtype=dt))
    else:
        sh = torch.zeros_like(asset.sh, dtype=dt)
        sh[:, 0] = asset.sh[:, 0]
    f = asset.means.dtype
    attributes = dict(asset.attributes)
    normals = attributes.get("normals")
    if normals is not None and normals.shape == (len(asset), 3) and normals.dtype.is_floating_point:
        lin = (
            torch.tensor(rot, dtype=dt)
            if cfg.keep_proportions
            else torch.linalg.inv(torch.tensor(lin, dtype=dt)).T
        )
        turned = normals.to(dt) @ lin.T  # normals transform by the inverse transpose of the linear part
        attributes["normals"] = (turned / turned.norm(dim=1, keepdim=True).clamp_min(1e-12)).to(normals.dtype)
        attributes["normals"][normals.norm(dim=1) == 0] = 0  # all-zero "no normal" rows stay zero
    moved = asset.replace(
        means=means.to(f),
        quats=quats.to(f),
        log_scales=log_scales.to(f),
        sh=sh.to(asset.sh.dtype),
        attributes=attributes,
    )
    info = {"rotation": rot.tolist(), "scale": scale, "asset_box": _box_json(asset_box)}
    return moved, info


def replace(
    scene: GaussianScene,
    mask: Tensor,
    asset: GaussianScene,
    *,
    cfg: ReplaceConfig = ReplaceConfig(),
    asset_source: dict[str, Any] | None = None,
    **overrides: Any,
) -> EditResult:
    """Remove the target and add ``asset`` fitted to the target's oriented box (see :class:`ReplaceConfig`;
    keyword ``overrides`` such as ``keep_proportions=False`` replace its fields).

    Non-target Gaussians stay bit-identical and in order; the asset's Gaussians are appended. The asset's
    SH is truncated/zero-padded to the scene's degree (so the scene's own rows keep their shape), and it
    is given the scene's attribute names (see ``_fit_attributes``; ``instance_id`` comes from the target).
    """
    t0 = time.perf_counter()
    try:
        cfg = dataclasses.replace(cfg, **overrides)
    except TypeError as e:
        raise ConfigError(f"replace: {e}") from None
    mask = check_mask(scene, mask)
    if len(asset) < 3:
        raise ConfigError(f"the asset has {len(asset)} Gaussians; at least 3 are needed to fit it")
    up = parse_up_axis(cfg.up_axis)
    asset_up = parse_up_axis(cfg.asset_up_axis) if cfg.asset_up_axis is not None else up
    asset = asset.to(scene.device)
    target_box = _box(scene.subset(mask), up, cfg)
    asset_box = _box(asset, asset_up, cfg)
    moved, info = fit_asset(asset, target_box, asset_box, cfg)
    k = scene.sh.shape[1]
    sh = moved.sh[:, :k]
    if sh.shape[1] < k:
        sh = torch.nn.functional.pad(sh, (0, 0, 0, k - sh.shape[1]))
    moved = GaussianScene(
        means=moved.means,
        quats=moved.quats.to(scene.quats.dtype),
        log_scales=moved.log_scales.to(scene.log_scales.dtype),
        opacity_logits=moved.opacity_logits.to(scene.opacity_logits.dtype),
        sh=sh.to(scene.sh.dtype),
        attributes=_fit_attributes(moved, scene, mask, cfg.inherit_attributes),
        meta=dict(scene.meta),
    )
    keep_idx = torch.nonzero(~mask).squeeze(1)
    kept = scene.subset(keep_idx)
    out = GaussianScene(
        means=torch.cat([kept.means, moved.means.to(scene.means.dtype)]),
        quats=torch.cat([kept.quats, moved.quats]),
        log_scales=torch.cat([kept.log_scales, moved.log_scales]),
        opacity_logits=torch.cat([kept.opacity_logits, moved.opacity_logits]),
        sh=torch.cat([kept.sh, moved.sh]),
        attributes={n: torch.cat([kept.attributes[n], moved.attributes[n]]) for n in kept.attributes},
        meta=dict(scene.meta),
    )
    record = base_record("replace", scene, mask)
    record["inputs"]["asset_tensors_sha256"] = scene_sha256(asset)
    record.update(
        parameters={"cfg": config_dict(cfg), "asset": asset_source or {"kind": "in-memory"}},
        target_box=_box_json(target_box),
        fit=info,
        sh_degree_asset=asset.sh_degree,
        removed_count=int(mask.sum()),
        added_count=len(moved),
        modified_count=0,
        num_gaussians_after=len(out),
        timings_s={"edit": time.perf_counter() - t0},
    )
    n_new = len(moved)
    return EditResult(
        scene=out,
        record=record,
        source_index=torch.cat([keep_idx.cpu(), torch.full((n_new,), -1, dtype=torch.long)]),
        modified=torch.cat([torch.zeros(len(kept), dtype=torch.bool), torch.ones(n_new, dtype=torch.bool)]),
    )


def asset_from_mask(scene: GaussianScene, mask: Tensor) -> GaussianScene:
    """Another object of the same scene as an asset (a copy of its Gaussians)."""
    mask = check_mask(scene, mask)
    return scene.subset(mask)


def load_asset(path: str | Path) -> GaussianScene:
    """A 3DGS PLY file as an asset (through realm's PLY reader)."""
    from realm.scene import read_ply  # lazily: the PLY reader lives in its own module

    loaded = read_ply(path)
    return loaded if isinstance(loaded, GaussianScene) else loaded.gaussians
