"""Training of the identity field on a frozen 3DGS scene."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from realm._io import resize_nearest
from realm._util import atomic_path
from realm.errors import ConfigError, SceneFormatError
from realm.field._config import FieldTrainConfig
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
    cfg: FieldTrainConfig = FieldTrainConfig(),
    backend: str = "auto",
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
    weights: Sequence | None = None,
    fingerprint: str | None = None,
    bank: dict[int, np.ndarray] | None = None,
) -> IdentityField:
    """Fit per-Gaussian features (N, D) and a linear classifier D -> ``num_ids`` so that the
    classified alpha-blended feature map of each view matches its id map (cross-entropy, id 0 ignored),
    plus the 3D regularisation (KL between each sampled Gaussian's id distribution and its k nearest
    neighbours'). Geometry is frozen (the scene is only read). Runs on the scene's device.

    ``weights``: optional per-view blend weights at the training resolution (see
    :func:`realm.render._weights.blend_weights`); with ``cfg.renderer`` 'weights'/'auto' on the CPU the
    feature maps are then sparse products instead of renders (computed here when not given).

    ``bank``: the association's id -> Gaussian indices (:attr:`realm.field.Association.gaussian_sets`),
    used by the bank loss (``cfg.bank_weight`` > 0).
    """
    assert len(id_maps) == len(cameras), (len(id_maps), len(cameras))
    if num_ids < 1:
        raise ConfigError("no instance ids to train on (all masks were empty or dropped)")
    dev = scene.device
    gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
    n = scene.num_gaussians
    cams = training_cameras(cameras, cfg.max_side)
    targets = _class_targets(cams, id_maps, dev)
    usable = [i for i, t in enumerate(targets) if bool((t >= 0).any())]
    maps = _FeatureMaps(scene, cams, cfg, backend, weights)
    if not usable:
        raise ConfigError("no view has any labelled pixel")
    model = _FieldModel.init(n, num_ids, cfg, gen, dev)
    reg = _Neighbours.of(scene, cfg)
    bank_idx, bank_cls = _bank_targets(bank if cfg.bank_weight > 0 else None, num_ids, dev)
    ckpt = _Checkpoint(Path(checkpoint) if checkpoint else None, fingerprint)
    start = ckpt.load(model, gen, dev) if resume else 0
    t0 = time.perf_counter()
    with _progress_bar(progress, cfg.steps, start) as report:
        for step in range(start, cfg.steps):
            pick = torch.randint(len(usable), (cfg.views_per_step,), generator=gen).tolist()
            loss = torch.zeros((), device=dev)
            for j in pick:
                v = usable[j]
                logits = model.classifier(maps.render(v, model.features))  # (H, W, K)
                loss = loss + F.cross_entropy(
                    logits.reshape(-1, num_ids), targets[v].reshape(-1), ignore_index=-1
                )
            loss = loss / len(pick)
            if cfg.reg_weight > 0 and reg.knn.shape[1] > 0 and step % cfg.reg_every == 0:
                s = torch.randint(n, (min(cfg.reg_samples, n),), generator=gen).to(dev)
                loss = loss + cfg.reg_weight * reg.kl(model, s)
            if len(bank_idx) and step % cfg.reg_every == 0:
                b = torch.randint(len(bank_idx), (min(cfg.reg_samples, len(bank_idx)),), generator=gen).to(
                    dev
                )
                logits = model.classifier(model.features.index_select(0, bank_idx[b]))
                loss = loss + cfg.bank_weight * F.cross_entropy(logits, bank_cls[b])
            model.opt.zero_grad(set_to_none=True)
            loss.backward()
            model.opt.step()
            # reading the loss synchronises with the device: only when someone looks at it
            last = step + 1 == cfg.steps
            if on_step is not None or (report is not None and (step % cfg.progress_every == 0 or last)):
                lv = float(loss.detach())
                if on_step is not None:
                    on_step(step, lv)
                if report is not None:
                    report(step + 1, lv)
            if cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
                ckpt.save(model, gen, step + 1)
    ckpt.save(model, gen, cfg.steps)
    train_s = time.perf_counter() - t0
    return IdentityField(
        features=model.features.detach(),
        weight=model.classifier.weight.detach().clone(),
        bias=model.classifier.bias.detach().clone(),
        ids=[],
        provenance={"train_seconds": train_s, "steps": cfg.steps, "resumed_from": start},
    )


def _bank_targets(
    bank: dict[int, np.ndarray] | None, num_ids: int, dev: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """The bank as (M,) Gaussian indices and (M,) classes (id - 1); empty without a bank."""
    if not bank:
        return torch.zeros(0, dtype=torch.int64, device=dev), torch.zeros(0, dtype=torch.int64, device=dev)
    ids = sorted(k for k in bank if 1 <= k <= num_ids and len(bank[k]))
    if not ids:
        return _bank_targets(None, num_ids, dev)
    idx = np.concatenate([np.asarray(bank[k], np.int64) for k in ids])
    cls = np.concatenate([np.full(len(bank[k]), k - 1, np.int64) for k in ids])
    return torch.as_tensor(idx, device=dev), torch.as_tensor(cls, device=dev)


def _class_targets(cams: Cameras, id_maps: Sequence[np.ndarray], dev: torch.device) -> list[torch.Tensor]:
    """Per view, (H, W) int64 classes at the training resolution: id - 1, -1 = ignored."""
    return [
        torch.as_tensor(
            resize_nearest(m, height=int(cams.height[i]), width=int(cams.width[i])).astype(np.int64) - 1,
            device=dev,
        )
        for i, m in enumerate(id_maps)
    ]


@dataclass
class _FieldModel:
    """What training optimises: per-Gaussian features, the linear classifier, their Adam."""

    features: torch.Tensor
    """(N, D) leaf tensor."""
    classifier: torch.nn.Linear
    opt: torch.optim.Adam

    @staticmethod
    def init(
        n: int, num_ids: int, cfg: FieldTrainConfig, gen: torch.Generator, dev: torch.device
    ) -> _FieldModel:
        """Seeded start: small random features, a scaled random classifier with zero bias."""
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
        return _FieldModel(features, classifier, opt)


class _FeatureMaps:
    """The (H, W, D) feature map of a training view: a sparse product of its blend weights
    ('weights'), gsplat's rasterisation set up once per view ('frozen'), or a full render."""

    def __init__(
        self, scene: GaussianScene, cams: Cameras, cfg: FieldTrainConfig, backend: str, weights: Any
    ):
        self.scene, self.cams, self.backend = scene, cams, backend
        dev = scene.device
        self.mode = (
            cfg.renderer if cfg.renderer != "auto" else ("frozen" if dev.type == "cuda" else "weights")
        )
        if self.mode == "weights" and weights is None:
            from realm.render._weights import view_blend_weights

            weights = view_blend_weights(scene, cams, backend=backend)
        self.weights = weights
        self._rasters: dict[int, Any] = {}

    def render(self, v: int, features: torch.Tensor) -> torch.Tensor:
        if self.mode == "weights":
            return self.weights[v].render(features)
        if self.mode == "frozen":
            if v not in self._rasters:
                from realm.render._frozen import FrozenRaster

                self._rasters[v] = FrozenRaster.build(self.scene, self.cams[v], backend=self.backend)
            return self._rasters[v].render(features)[0]
        from realm.render import render

        out = render(
            self.scene, self.cams[v], features=features, rgb=False, depth="none", backend=self.backend
        )
        assert out.features is not None
        return out.features[0]


@dataclass
class _Neighbours:
    """The 3D regularisation's neighbour graph."""

    knn: torch.Tensor
    """(N, k) indices of each Gaussian's nearest others."""
    far: torch.Tensor | None
    """(N, k) bool: neighbours beyond ``reg_max_distance`` (their KL is not counted), or None."""

    @staticmethod
    def of(scene: GaussianScene, cfg: FieldTrainConfig) -> _Neighbours:
        knn = torch.as_tensor(knn_indices(scene.means.detach().cpu().numpy(), cfg.reg_k), device=scene.device)
        far = None
        if cfg.reg_max_distance > 0 and knn.numel():
            far = (scene.means[knn] - scene.means[:, None]).norm(dim=-1) > cfg.reg_max_distance
        return _Neighbours(knn, far)

    def kl(self, model: _FieldModel, s: torch.Tensor) -> torch.Tensor:
        """Mean KL between the sampled Gaussians' ``s`` id distributions and their neighbours'."""
        # index_select, not features[idx]: advanced indexing's backward (index_put_ with accumulate)
        # sums duplicate indices in a thread-dependent order on the CPU, so two runs would differ;
        # index_select's (index_add_) does not
        nb = self.knn[s]  # (S, k)
        logp = F.log_softmax(model.classifier(model.features.index_select(0, s)), -1)  # (S, K)
        f_nb = model.features.index_select(0, nb.reshape(-1)).reshape(*nb.shape, -1)  # (S, k, D)
        logq = F.log_softmax(model.classifier(f_nb), -1)  # (S, k, K)
        kl = (logp.exp()[:, None] * (logp[:, None] - logq)).sum(-1)  # (S, k)
        if self.far is not None:
            kl = kl.masked_fill(self.far[s], 0.0)
        return kl.mean()


@dataclass
class _Checkpoint:
    """Training state saved atomically every ``checkpoint_every`` steps (None: no checkpoints)."""

    path: Path | None
    fingerprint: str | None = None
    """What the state belongs to (scene, masks, config); a checkpoint of anything else is refused."""

    def load(self, model: _FieldModel, gen: torch.Generator, dev: torch.device) -> int:
        """Restore the state when the file exists; returns the step to continue from (0: none)."""
        if self.path is None or not self.path.is_file():
            return 0
        try:
            state = torch.load(self.path, map_location=dev, weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a format problem
            raise SceneFormatError(self.path, f"unreadable checkpoint ({type(e).__name__})") from None
        if not isinstance(state, dict) or state.get("fingerprint") != self.fingerprint:
            raise ConfigError(
                f"{self.path}: checkpoint belongs to another scene, mask source or training config; "
                "delete it or run without --resume"
            )
        with torch.no_grad():
            model.features.copy_(state["features"])
        model.classifier.load_state_dict(state["classifier"])
        model.opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        return int(state["step"])

    def save(self, model: _FieldModel, gen: torch.Generator, step: int) -> None:
        if self.path is None:
            return
        with atomic_path(self.path) as tmp:
            torch.save(
                {
                    "features": model.features.detach(),
                    "classifier": model.classifier.state_dict(),
                    "optimizer": model.opt.state_dict(),
                    "generator": gen.get_state(),
                    "step": step,
                    "fingerprint": self.fingerprint,
                },
                tmp,
            )


@contextmanager
def _progress_bar(show: bool, steps: int, start: int) -> Iterator[Callable[[int, float], None] | None]:
    """A rich progress bar of the training steps; yields ``report(completed, loss)`` (None: no bar)."""
    if not show:
        yield None
        return
    from rich.progress import BarColumn, TextColumn, TimeRemainingColumn

    from realm._progress import Progress

    prog = Progress(
        TextColumn("identity field"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TimeRemainingColumn(),
        transient=False,
    )
    prog.start()
    task = prog.add_task("train", total=steps, completed=start, loss=float("nan"))
    try:
        yield lambda completed, loss: prog.update(task, completed=completed, loss=loss)
    finally:
        prog.stop()
