"""Local refinement: per-Gaussian mask values optimised so that their renders match the local 2D masks."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from realm._io import resize_nearest
from realm.agent._config import QueryConfig
from realm.field import IdentityField
from realm.render import project_means
from realm.scene import Cameras, GaussianScene


def refine_mask(
    scene: GaussianScene,
    field: IdentityField,
    coarse: np.ndarray,
    cams: Cameras,
    masks: list[np.ndarray],
    regions: list[np.ndarray],
    *,
    cfg: QueryConfig,
    backend: str = "auto",
    target_id: int | None = None,
    timings: dict[str, float] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> np.ndarray:
    """Optimise per-Gaussian mask values so that their rendering matches the local 2D masks (L1).

    Views are cropped to a common window around the target (so that one batched render per step
    suffices and only Gaussians that can matter are rasterised); Gaussians that project into the
    windows take part; all others keep their coarse value, and so do those the identity field is sure
    about (``QueryConfig.refine_confidence``, given ``target_id``): a few noisy 2D masks then only
    decide what the field left ambiguous.
    """
    dev = scene.device
    # rescale to the refinement resolution
    s = min(1.0, cfg.refine_max_side / float(max(int(cams.width.max()), int(cams.height.max()))))
    small = cams.scaled(s) if s < 1.0 else cams
    tm = [
        resize_nearest(m, height=int(small.height[i]), width=int(small.width[i])) for i, m in enumerate(masks)
    ]
    tr = [
        resize_nearest(r, height=int(small.height[i]), width=int(small.width[i]))
        for i, r in enumerate(regions)
    ]
    mg = cfg.candidate_margin_px
    window = _crop_windows(small, tm, tr, margin=mg)
    if window is None:
        return coarse.copy()
    crop_cams, targets = window
    ch, cw = targets[0].shape
    target = torch.as_tensor(np.stack(targets).astype(np.float32), device=dev)  # (C, ch, cw)

    # Gaussians that can matter: centre projects into a window (with margin)
    with torch.no_grad():
        uv, z = project_means(scene, crop_cams)
    inside = (
        (uv[..., 0] >= -mg) & (uv[..., 0] < cw + mg) & (uv[..., 1] >= -mg) & (uv[..., 1] < ch + mg) & (z > 0)
    ).any(0)
    cand = torch.nonzero(inside).squeeze(1)
    if len(cand) == 0 or cfg.steps <= 0:  # nothing to optimise: skip the weights/renders
        return coarse.copy()
    sub = scene.subset(cand)
    base = torch.as_tensor(coarse, device=dev)[cand].float()
    logit = ((base * 2 - 1) * cfg.init_logit).clone().requires_grad_(True)
    opt = torch.optim.Adam([logit], lr=cfg.refine_lr)
    # geometry is frozen: the crops' sparse blend weights are computed once (by the reference
    # rasteriser on the CPU, from gsplat's per-pixel lists on CUDA); a step is one sparse product
    from realm.render._frozen import FrozenRaster

    fr = FrozenRaster.build(sub, crop_cams, backend=backend, mode="weights")
    # only Gaussians that visibly contribute take part: Adam would move near-invisible ones
    # (tiny, noisy gradients) as far as visible ones
    frozen = fr.weight_mass() < cfg.min_refine_weight
    if cfg.refine_confidence < 1.0 and target_id is not None:
        with torch.no_grad():
            prob = field.classify(field.features[cand]).softmax(-1)[:, target_id - 1]
        frozen |= (prob >= cfg.refine_confidence) | (prob <= 1.0 - cfg.refine_confidence)
    frozen_idx = torch.nonzero(frozen).squeeze(1)  # once: boolean indexing syncs every step
    t_steps = clock()

    def forward() -> torch.Tensor:
        return fr.render(torch.sigmoid(logit)[:, None])[..., 0]

    # L1 to the local 2D masks; background pixels in a band of refine_ignore_px around each mask
    # do not count: a mask a pixel too tight (as SAM's and the simulated segmenter's can be) would
    # otherwise switch off the object's edge Gaussians, while a mask a pixel too wide cannot switch
    # on the confidently-background Gaussians there (they are frozen), so errors would only erode
    care = torch.ones_like(target)
    if cfg.refine_ignore_px > 0:
        r_px = cfg.refine_ignore_px
        grown = torch.nn.functional.max_pool2d(target[:, None], 2 * r_px + 1, 1, r_px)[:, 0]
        care = 1.0 - (grown - target)  # (C, ch, cw): 0 on the band, 1 elsewhere
    norm = care.sum().clamp_min(1.0)
    for _ in range(cfg.steps):
        loss = (care * (forward() - target).abs()).sum() / norm
        opt.zero_grad(set_to_none=True)
        loss.backward()
        assert logit.grad is not None
        logit.grad.index_fill_(0, frozen_idx, 0.0)
        opt.step()
    if timings is not None:  # the optimisation loop alone (the rest of ours_refine is set-up)
        timings["refine_steps_only"] = clock() - t_steps
    refined = coarse.copy()
    keep = ~frozen
    refined[cand[keep].cpu().numpy()] = (torch.sigmoid(logit[keep]) > cfg.threshold).detach().cpu().numpy()
    return refined


def _crop_windows(
    small: Cameras, masks: list[np.ndarray], regions: list[np.ndarray], *, margin: int
) -> tuple[Cameras, list[np.ndarray]] | None:
    """One common window size around (mask | coarse region) of every view (plus ``margin`` pixels),
    centred on each view's box: the cropped cameras and mask crops of the views that show anything
    (None when none does)."""
    tm, tr = masks, regions
    # common crop window around (mask | coarse region) of every view
    boxes: dict[int, tuple[int, int, int, int]] = {}  # view position -> XYXY box of what it shows
    for i, (m, r) in enumerate(zip(tm, tr, strict=True)):
        ys, xs = np.nonzero(m | r)
        if len(xs):
            boxes[i] = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    if not boxes:
        return None
    mg = margin
    cw = min(int(small.width.min()), max(b[2] - b[0] for b in boxes.values()) + 2 * mg)
    ch = min(int(small.height.min()), max(b[3] - b[1] for b in boxes.values()) + 2 * mg)
    crops, targets = [], []
    for i, (x0, y0, x1, y1) in boxes.items():
        w, h = int(small.width[i]), int(small.height[i])
        ox = int(np.clip((x0 + x1) // 2 - cw // 2, 0, w - cw))
        oy = int(np.clip((y0 + y1) // 2 - ch // 2, 0, h - ch))
        c = small[i]
        crops.append(
            Cameras(
                world_to_cam=c.world_to_cam,
                fx=c.fx,
                fy=c.fy,
                cx=c.cx - ox,
                cy=c.cy - oy,
                width=np.array([cw]),
                height=np.array([ch]),
                names=c.names,
            )
        )
        targets.append(tm[i][oy : oy + ch, ox : ox + cw])
    return Cameras.concat(crops), targets
