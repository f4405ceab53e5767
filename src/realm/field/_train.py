"""Training of the identity field on a frozen 3DGS scene."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from realm._util import atomic_path, resize_nearest
from realm.errors import ConfigError, SceneFormatError
from realm.field._config import TrainConfig
from realm.field._field import IdentityField
from realm.scene import Cameras, GaussianScene


def knn_indices(means: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices of each point's k nearest other points (scipy cKDTree)."""
    from scipy.spatial import cKDTree

    n = len(means)
    if n <= 1:
        return np.zeros((n, 0), np.int64)
    k = min(k, n - 1)
    _, idx = cKDTree(means).query(means, k=k + 1)
    return idx[:, 1:].astype(np.int64)


def training_cameras(cameras: Cameras, max_side: int) -> Cameras:
    """Cameras downscaled so that their longer side is at most ``max_side`` (never upscaled)."""
    out = []
    for i in range(len(cameras)):
        c = cameras[i]
        s = min(1.0, max_side / max(int(c.width[0]), int(c.height[0])))
        out.append(c.scaled(s) if s < 1.0 else c)
    return Cameras.concat(out)


def train_field(
    scene: GaussianScene,
    cameras: Cameras,
    id_maps: Sequence[np.ndarray],
    num_ids: int,
    *,
    cfg: TrainConfig = TrainConfig(),
    backend: str = "auto",
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
    weights: Sequence | None = None,
    fingerprint: str | None = None,
) -> IdentityField:
    """Fit per-Gaussian features (N, D) and a linear classifier D -> ``num_ids`` so that the
    classified alpha-blended feature map of each view matches its id map (cross-entropy, id 0 ignored),
    plus the 3D regularisation (KL between each sampled Gaussian's id distribution and its k nearest
    neighbours'). Geometry is frozen (the scene is only read). Runs on the scene's device.

    ``weights``: optional per-view blend weights at the training resolution (see
    :func:`realm.render._weights.blend_weights`); with ``cfg.renderer`` 'weights'/'auto' on the CPU the
    feature maps are then sparse products instead of renders (computed here when not given).
    """
    from realm.render import render

    assert len(id_maps) == len(cameras), (len(id_maps), len(cameras))
    if num_ids < 1:
        raise ValueError("no instance ids to train on (all masks were empty or dropped)")
    dev = scene.device
    gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
    n = scene.num_gaussians
    cams = training_cameras(cameras, cfg.max_side)
    targets = [
        torch.as_tensor(
            resize_nearest(m, int(cams.width[i]), int(cams.height[i])).astype(np.int64) - 1, device=dev
        )
        for i, m in enumerate(id_maps)
    ]  # class = id - 1, -1 = ignore
    usable = [i for i, t in enumerate(targets) if bool((t >= 0).any())]
    mode = cfg.renderer if cfg.renderer != "auto" else ("frozen" if dev.type == "cuda" else "weights")
    rasters: dict[int, Any] = {}  # 'frozen': per view, rasterisation set up once (geometry is frozen)
    if mode == "weights" and weights is None:
        from realm.render._weights import view_blend_weights

        weights = view_blend_weights(scene, cams, backend=backend)
    if not usable:
        raise ValueError("no view has any labelled pixel")

    features = (torch.randn(n, cfg.feature_dim, generator=gen) * 0.1).to(dev).requires_grad_(True)
    classifier = torch.nn.Linear(cfg.feature_dim, num_ids)
    with torch.no_grad():
        classifier.weight.copy_(
            torch.randn(num_ids, cfg.feature_dim, generator=gen) * (1.0 / cfg.feature_dim**0.5)
        )
        classifier.bias.zero_()
    classifier = classifier.to(dev)
    opt = torch.optim.Adam(
        [
            {"params": [features], "lr": cfg.lr_features},
            {"params": classifier.parameters(), "lr": cfg.lr_classifier},
        ]
    )
    knn = torch.as_tensor(knn_indices(scene.means.detach().cpu().numpy(), cfg.reg_k), device=dev)
    if cfg.reg_max_distance > 0 and knn.numel():
        far = (scene.means[knn] - scene.means[:, None]).norm(dim=-1) > cfg.reg_max_distance
    else:
        far = None

    start = 0
    ckpt = Path(checkpoint) if checkpoint else None
    if resume and ckpt is not None and ckpt.is_file():
        try:
            state = torch.load(ckpt, map_location=dev, weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a format problem
            raise SceneFormatError(ckpt, f"unreadable checkpoint ({type(e).__name__})") from None
        if not isinstance(state, dict) or state.get("fingerprint") != fingerprint:
            raise ConfigError(
                f"{ckpt}: checkpoint belongs to another scene, mask source or training config; "
                "delete it or run without --resume"
            )
        with torch.no_grad():
            features.copy_(state["features"])
        classifier.load_state_dict(state["classifier"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        start = int(state["step"])

    def save_ckpt(step: int) -> None:
        if ckpt is None:
            return
        with atomic_path(ckpt) as tmp:
            torch.save(
                {
                    "features": features.detach(),
                    "classifier": classifier.state_dict(),
                    "optimizer": opt.state_dict(),
                    "generator": gen.get_state(),
                    "step": step,
                    "fingerprint": fingerprint,
                },
                tmp,
            )

    prog = None
    task = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        prog = Progress(
            TextColumn("identity field"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total}"),
            TextColumn("loss {task.fields[loss]:.4f}"),
            TimeRemainingColumn(),
            transient=False,
        )
        prog.start()
        task = prog.add_task("train", total=cfg.steps, completed=start, loss=float("nan"))
    t0 = time.perf_counter()
    try:
        for step in range(start, cfg.steps):
            pick = torch.randint(len(usable), (cfg.views_per_step,), generator=gen).tolist()
            loss = torch.zeros((), device=dev)
            for j in pick:
                v = usable[j]
                if mode == "weights":
                    fmap = weights[v].render(features)  # (H, W, D)
                elif mode == "frozen":
                    if v not in rasters:
                        from realm.render._frozen import FrozenRaster

                        rasters[v] = FrozenRaster.build(scene, cams[v], backend=backend)
                    fmap = rasters[v].render(features)[0]
                else:
                    fmap = render(
                        scene, cams[v], features=features, rgb=False, depth="none", backend=backend
                    ).features[0]
                logits = classifier(fmap)  # (H, W, K)
                loss = loss + F.cross_entropy(
                    logits.reshape(-1, num_ids), targets[v].reshape(-1), ignore_index=-1
                )
            loss = loss / len(pick)
            if cfg.reg_weight > 0 and knn.shape[1] > 0 and step % cfg.reg_every == 0:
                s = torch.randint(n, (min(cfg.reg_samples, n),), generator=gen).to(dev)
                # index_select, not features[idx]: advanced indexing's backward (index_put_ with
                # accumulate) sums duplicate indices in a thread-dependent order on the CPU, so two
                # runs would differ; index_select's (index_add_) does not
                nb = knn[s]  # (S, k)
                logp = F.log_softmax(classifier(features.index_select(0, s)), -1)  # (S, K)
                f_nb = features.index_select(0, nb.reshape(-1)).reshape(*nb.shape, -1)  # (S, k, D)
                logq = F.log_softmax(classifier(f_nb), -1)  # (S, k, K)
                kl = (logp.exp()[:, None] * (logp[:, None] - logq)).sum(-1)  # (S, k)
                if far is not None:
                    kl = kl.masked_fill(far[s], 0.0)
                loss = loss + cfg.reg_weight * kl.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            # reading the loss synchronises with the device: only when someone looks at it
            last = step + 1 == cfg.steps
            if on_step is not None or (prog is not None and (step % cfg.progress_every == 0 or last)):
                lv = float(loss.detach())
                if on_step is not None:
                    on_step(step, lv)
                if prog is not None:
                    prog.update(task, completed=step + 1, loss=lv)
            if cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
                save_ckpt(step + 1)
    finally:
        if prog is not None:
            prog.stop()
    save_ckpt(cfg.steps)
    train_s = time.perf_counter() - t0
    return IdentityField(
        features=features.detach(),
        weight=classifier.weight.detach().clone(),
        bias=classifier.bias.detach().clone(),
        ids=[],
        provenance={"train_seconds": train_s, "steps": cfg.steps, "resumed_from": start},
    )


def gaussian_id_table(field: IdentityField) -> list[dict]:
    """Per global id: the number of Gaussians labelled with it."""
    labels = field.gaussian_labels().cpu().numpy()
    counts = np.bincount(labels, minlength=field.num_ids + 1)
    return [{"id": k, "gaussians": int(counts[k])} for k in range(1, field.num_ids + 1)]
