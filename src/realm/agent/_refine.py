"""Local refinement: per-Gaussian mask values optimised so that their renders match the local 2D masks."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from realm._io import resize_nearest
from realm.agent._config import QueryConfig
from realm.field import IdentityField
from realm.render import FrozenRaster, project_means
from realm.scene import Cameras, GaussianScene


@dataclass(frozen=True)
class RefineJob:
    """One target of :func:`refine_masks`: its coarse mask and its local views."""

    coarse: np.ndarray
    """(N,) bool coarse 3D mask."""
    cams: Cameras
    """The C local views."""
    masks: list[np.ndarray]
    """C (H, W) bool 2D masks of the target, one per view."""
    regions: list[np.ndarray]
    """C (H, W) bool rendered coarse regions (the crop windows hold mask | region)."""
    target_id: int | None = None
    """The target's field id (None: ``refine_confidence`` freezes nothing)."""


@dataclass
class _Problem:
    """A job set up for the optimisation: the Gaussians it moves, their renderer, the fixed Gaussians'
    share of each pixel, the targets and the loss weights."""

    cand: torch.Tensor  # (L,) long: the Gaussians optimised (scene indices)
    logit: torch.Tensor  # (L,) their values (a leaf)
    fr: FrozenRaster  # renders the L optimised Gaussians (or, see ``scatter``, every candidate)
    offset: torch.Tensor  # (C, ch, cw) what the fixed candidates (at their coarse values) add to each pixel
    target: torch.Tensor  # (C, ch, cw) float 2D masks
    care: torch.Tensor  # (C, ch, cw) 0 on the ignored band around each mask, 1 elsewhere
    norm: torch.Tensor  # () the care weights' sum
    scatter: tuple[torch.Tensor, torch.Tensor] | None = None
    """gsplat's raster mode (which cannot drop Gaussians): every candidate's value (M,) and the
    optimised ones' positions in it; ``fr`` then renders all M and ``offset`` is 0."""

    def loss(self) -> torch.Tensor:
        vals = torch.sigmoid(self.logit)
        if self.scatter is not None:
            vals = self.scatter[0].index_put((self.scatter[1],), vals)
        pred = self.offset + self.fr.render(vals[:, None])[..., 0]
        return (self.care * (pred - self.target).abs()).sum() / self.norm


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
    job = RefineJob(coarse, cams, masks, regions, target_id)
    return refine_masks(scene, field, [job], cfg=cfg, backend=backend, timings=timings, clock=clock)[0]


def refine_masks(
    scene: GaussianScene,
    field: IdentityField,
    jobs: Sequence[RefineJob],
    *,
    cfg: QueryConfig,
    backend: str = "auto",
    timings: dict[str, float] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> list[np.ndarray]:
    """:func:`refine_mask` for several targets in ONE optimisation: one Adam over every target's values,
    one backward per step through the sum of the targets' losses. A target's loss depends on its own
    values alone and Adam is elementwise, so each result is the one :func:`refine_mask` gives for it
    alone (``tests/agent/test_refine.py``); what is shared is the step loop (one backward, one
    optimiser step: fewer launches on a GPU)."""
    problems = [_setup(scene, field, j, cfg=cfg, backend=backend) for j in jobs]
    live = [p for p in problems if p is not None]
    t_steps = clock()
    if live:
        opt = torch.optim.Adam([p.logit for p in live], lr=cfg.refine_lr)
        for _ in range(cfg.steps):
            loss = torch.stack([p.loss() for p in live]).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    if timings is not None:  # the optimisation loop alone (the rest of ours_refine is set-up)
        timings["refine_steps_only"] = clock() - t_steps
    out = []
    for j, prob in zip(jobs, problems, strict=True):
        refined = j.coarse.copy()
        if prob is not None:
            values = (torch.sigmoid(prob.logit) > cfg.threshold).detach().cpu().numpy()
            refined[prob.cand.cpu().numpy()] = values
        out.append(refined)
    return out


def _setup(
    scene: GaussianScene, field: IdentityField, job: RefineJob, *, cfg: QueryConfig, backend: str
) -> _Problem | None:
    """Crop windows, candidates, frozen renderer and loss weights of ``job`` (None: nothing to
    optimise; the coarse mask stays)."""
    dev = scene.device
    cams = job.cams
    # rescale to the refinement resolution
    small = cams.fit_max_side(cfg.refine_max_side)
    tm = [
        resize_nearest(m, height=int(small.height[i]), width=int(small.width[i]))
        for i, m in enumerate(job.masks)
    ]
    tr = [
        resize_nearest(r, height=int(small.height[i]), width=int(small.width[i]))
        for i, r in enumerate(job.regions)
    ]
    mg = cfg.candidate_margin_px
    window = _crop_windows(small, tm, tr, margin=mg)
    if window is None:
        return None
    crop_cams, targets = window
    ch, cw = targets[0].shape
    target = torch.as_tensor(np.stack(targets).astype(np.float32), device=dev)  # (C, ch, cw)

    cand = crop_candidates(scene, crop_cams, margin=mg)
    if len(cand) == 0 or cfg.steps <= 0:  # nothing to optimise: skip the weights/renders
        return None
    sure = torch.zeros(len(cand), dtype=torch.bool, device=dev)
    if cfg.refine_confidence < 1.0 and job.target_id is not None:
        with torch.no_grad():
            prob = field.target_probability(cand, job.target_id)
        sure = (prob >= cfg.refine_confidence) | (prob <= 1.0 - cfg.refine_confidence)
        if bool(sure.all()):  # the field is sure of every candidate: nothing moves, no weights needed
            return None
    sub = scene.subset(cand)
    base = torch.as_tensor(job.coarse, device=dev)[cand].float()
    init = (base * 2 - 1) * cfg.init_logit
    # geometry is frozen: the crops' sparse blend weights are computed once (by the reference
    # rasteriser on the CPU, from gsplat's per-pixel lists on CUDA); a step is one sparse product
    fr = FrozenRaster.build(sub, crop_cams, backend=backend, mode="weights")
    # only Gaussians that visibly contribute take part: Adam would move near-invisible ones
    # (tiny, noisy gradients) as far as visible ones
    frozen = (fr.weight_mass() < cfg.min_refine_weight) | sure
    # a frozen Gaussian keeps its coarse value (Adam never moves a value whose gradient is always 0), so
    # only the others are optimised; the frozen ones' share of each pixel is rendered once
    moved = torch.nonzero(~frozen).squeeze(1)
    if len(moved) == 0:
        return None
    values = torch.sigmoid(init)
    fr_moved = fr.columns(moved)
    scatter = None
    if fr_moved is None:  # every candidate rendered at each step, the fixed ones at their values
        offset = torch.zeros((), device=dev)
        scatter = (values.masked_fill(~frozen, 0.0), moved)
        fr_moved = fr
    else:
        with torch.no_grad():
            offset = fr.render(values.masked_fill(~frozen, 0.0)[:, None])[..., 0]
    logit = init[moved].clone().requires_grad_(True)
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
    return _Problem(cand[moved], logit, fr_moved, offset, target, care, norm, scatter)


def crop_candidates(scene: GaussianScene, crop_cams: Cameras, *, margin: int) -> torch.Tensor:
    """(M,) int64 the refinement's crop of the scene: the Gaussians whose centre projects in front of
    some crop camera within ``margin`` pixels of its window (the only ones that can matter there)."""
    ch, cw = int(crop_cams.height[0]), int(crop_cams.width[0])
    with torch.no_grad():
        uv, z = project_means(scene, crop_cams)
    mg = margin
    inside = (
        (uv[..., 0] >= -mg) & (uv[..., 0] < cw + mg) & (uv[..., 1] >= -mg) & (uv[..., 1] < ch + mg) & (z > 0)
    ).any(0)
    return torch.nonzero(inside).squeeze(1)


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
