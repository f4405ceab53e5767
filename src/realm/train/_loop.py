"""The training loop: one image per step, L1 + D-SSIM, Adam per parameter, densification beside it."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from realm._util import resolve_device
from realm.errors import ConfigError
from realm.scene import GaussianScene
from realm.train._checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint
from realm.train._config import TrainConfig
from realm.train._data import Capture, load_capture
from realm.train._init import initial_params, scene_scale
from realm.train._metrics import psnr, ssim
from realm.train._output import write_contact_sheet, write_iteration, write_report, write_static
from realm.train._strategy import initial_state, make_strategy, strategy_post_backward

_LRS = ("means", "scales", "quats", "opacities", "sh0", "shN")
"""Parameter names, each with its own Adam."""
_GIB = 1024**3


def _optimizers(
    params: torch.nn.ParameterDict, cfg: TrainConfig, scale: float
) -> dict[str, torch.optim.Adam]:
    lrs = {
        "means": cfg.means_lr * scale,
        "scales": cfg.scales_lr,
        "quats": cfg.quats_lr,
        "opacities": cfg.opacities_lr,
        "sh0": cfg.sh0_lr,
        "shN": cfg.shN_lr,
    }
    return {k: torch.optim.Adam([params[k]], lr=lrs[k], eps=cfg.adam_eps) for k in _LRS}


def _as_scene(params: torch.nn.ParameterDict) -> GaussianScene:
    return GaussianScene(
        means=params["means"],
        quats=params["quats"],
        log_scales=params["scales"],
        opacity_logits=params["opacities"],
        sh=torch.cat([params["sh0"], params["shN"]], dim=1),
    )


class _Renderer:
    """Renders one camera of the capture: gsplat's ``rasterization`` on CUDA, realm's torch backend elsewhere.

    Returns the (H, W, 3) image and the ``info`` dict the densifiers read (``means2d`` with its gradient,
    ``radii``, ``width``, ``height``, ``n_cameras``)."""

    def __init__(self, capture: Capture, device: torch.device, background: tuple[float, float, float]):
        self.capture, self.device = capture, device
        self.bg = torch.tensor([background], dtype=torch.float32, device=device)  # (1, 3)
        self.cuda = device.type == "cuda"
        if self.cuda:
            from gsplat import rasterization

            self.rasterization = rasterization
            self.viewmats = capture.cameras.viewmats(device)  # (C, 4, 4)
            self.Ks = capture.cameras.Ks(device)  # (C, 3, 3)

    def __call__(
        self, params: torch.nn.ParameterDict, i: int, sh_degree: int
    ) -> tuple[Tensor, dict[str, Any]]:
        cams = self.capture.cameras
        w, h = int(cams.width[i]), int(cams.height[i])
        if self.cuda:
            colors = torch.cat([params["sh0"], params["shN"]], dim=1)
            img, _, info = self.rasterization(
                params["means"],
                params["quats"],
                torch.exp(params["scales"]),
                torch.sigmoid(params["opacities"]),
                colors,
                self.viewmats[i : i + 1],
                self.Ks[i : i + 1],
                w,
                h,
                sh_degree=sh_degree,
                backgrounds=self.bg,
                packed=False,
            )
            return img[0], info
        from realm.render import render

        out = render(
            _as_scene(params),
            cams[i : i + 1],
            sh_degree=sh_degree,
            backgrounds=self.bg[0],
            depth="none",
            backend="torch",
        )
        info = {
            "means2d": out.meta["means2d"],
            "radii": out.meta["radii_xy"],
            "width": w,
            "height": h,
            "n_cameras": 1,
            "gaussian_ids": None,
        }
        assert out.colors is not None
        return out.colors[0], info


def _image(capture: Capture, i: int, device: torch.device) -> Tensor:
    """(H, W, 3) float32 in [0, 1] on ``device``; images stay uint8 on the host and move one per step."""
    img = capture.images[i]
    return img.to(device, non_blocking=True).float() / 255.0


def _order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The training views' order in ``epoch`` (a permutation seeded by (seed, epoch))."""
    return np.random.default_rng([seed, epoch]).permutation(n)


@torch.no_grad()
def evaluate(
    params: torch.nn.ParameterDict, capture: Capture, render: _Renderer, sh_degree: int, device: torch.device
) -> tuple[dict[str, Any], list[tuple[np.ndarray, np.ndarray]]]:
    """PSNR/SSIM of every held-out view and their means; also the (render, photo) uint8 pairs."""
    views, pairs = [], []
    for i in capture.test.tolist():
        img, _ = render(params, i, sh_degree)
        img = img.clamp(0, 1)
        gt = _image(capture, i, device)
        views.append(
            {"name": capture.cameras.names[i], "psnr": float(psnr(img, gt)), "ssim": float(ssim(img, gt))}
        )
        pairs.append(((img * 255 + 0.5).to(torch.uint8).cpu().numpy(), capture.images[i].numpy()))
    summary = {
        "psnr": float(np.mean([v["psnr"] for v in views])) if views else None,
        "ssim": float(np.mean([v["ssim"] for v in views])) if views else None,
        "views": views,
    }
    return summary, pairs


def _sheet_rows(pairs: list, k: int) -> list:
    if len(pairs) <= k:
        return pairs
    return [pairs[int(j)] for j in np.linspace(0, len(pairs) - 1, k).round()]


def _prepare_out(out: Path, *, resume: bool, overwrite: bool) -> None:
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise ConfigError(f"{out}: nothing to resume (no {CHECKPOINT})")
        return
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ConfigError(
                f"{out} is not empty (pass --resume to continue a run or --overwrite to replace it)"
            )
        if not (out / "cfg.json").is_file():
            raise ConfigError(f"{out} is not a realm train output (no cfg.json); not replacing it")
        shutil.rmtree(out)


def train_scene(
    path: str | Path,
    out: str | Path,
    *,
    config: TrainConfig = TrainConfig(),
    device: str | torch.device = "auto",
    images: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_step: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train 3D Gaussians on the capture ``path`` and write the scene folder ``out`` (see ``_output``).

    Args:
        path: a capture folder (COLMAP ``sparse/0`` + images, or ``transforms.json`` + images).
        out: output folder.
        config: training options.
        device: "auto", "cpu" or "cuda" (CUDA trains with gsplat, the CPU with realm's torch renderer).
        images: images folder of the capture, when not the default.
        resume: continue from ``out``'s checkpoint (the config is the checkpoint's).
        overwrite: replace an earlier output in ``out``.
        progress: show a progress bar.
        on_step: called with the number of completed steps after each step (tests interrupt through it).
        log: where one-line notes go.

    Returns the report also written to ``out/train.json``.
    """
    out = Path(out)
    dev = resolve_device(device)
    _prepare_out(out, resume=resume, overwrite=overwrite)
    ckpt = load_checkpoint(out) if resume else None
    cfg = TrainConfig.from_json(ckpt["extra"]["config"]) if ckpt is not None else config
    if cfg.steps < 1:
        raise ConfigError(f"steps must be >= 1, got {cfg.steps}")
    capture = load_capture(
        path, data_factor=cfg.data_factor, test_every=cfg.test_every, background=cfg.background, images=images
    )
    for note in capture.notes:
        log(note)
    scale = scene_scale(capture.cameras[capture.train])
    if ckpt is None:
        init = initial_params(
            capture.cameras[capture.train],
            capture.points,
            init=cfg.init,
            num_random=cfg.init_num_points,
            extent=cfg.init_extent,
            min_view_fraction=cfg.init_min_view_fraction,
            init_opacity=cfg.init_opacity,
            init_scale=cfg.init_scale,
            sh_degree=cfg.sh_degree,
            seed=cfg.seed,
            device=dev,
        )
        write_static(out, capture, cfg)
    else:
        init = ckpt["params"]
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(init[k].to(dev).contiguous()) for k in _LRS})
    optimizers = _optimizers(params, cfg, scale)
    strategy = make_strategy(cfg, dev)
    state = initial_state(strategy, params, optimizers, scale)
    start, elapsed, evaluations = 0, 0.0, []
    if ckpt is not None:
        for k, o in optimizers.items():
            o.load_state_dict(ckpt["optimizers"][k])
        state.update({k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in ckpt["strategy_state"].items()})
        start, elapsed, evaluations = ckpt["step"], ckpt["extra"]["elapsed_s"], ckpt["extra"]["evaluations"]
        log(f"resuming from step {start}")
    if dev.type == "cuda":
        torch.manual_seed(cfg.seed + start)
        torch.cuda.reset_peak_memory_stats(dev)
    if dev.type == "cuda":  # page-locked once, so that each step's upload is asynchronous
        capture.images = [im.pin_memory() for im in capture.images]
    render = _Renderer(capture, dev, cfg.background)
    n_train = len(capture.train)
    eval_at = {s for s in cfg.eval_steps if 0 < s <= cfg.steps} | {cfg.steps}
    log(
        f"training {len(params['means'])} Gaussians on {n_train} views ({len(capture.test)} held out), "
        f"{cfg.steps} steps on {dev} ({'gsplat' if dev.type == 'cuda' else 'torch renderer'})"
    )
    bar = _Bar(progress, cfg.steps, start)
    order, order_epoch = np.empty(0, np.int64), -1
    t0 = time.perf_counter()
    try:
        for step in range(start, cfg.steps):
            epoch, pos = divmod(step, n_train)
            if epoch != order_epoch:
                order, order_epoch = _order(cfg.seed, epoch, n_train), epoch
            i = int(capture.train[order[pos]])
            gt = _image(capture, i, dev)
            sh_degree = min(step // cfg.sh_degree_interval, cfg.sh_degree)
            means_lr = cfg.means_lr * scale * cfg.means_lr_final ** (step / cfg.steps)
            optimizers["means"].param_groups[0]["lr"] = means_lr
            img, info = render(params, i, sh_degree)
            strategy.step_pre_backward(params, optimizers, state, step, info)
            l1 = (img - gt).abs().mean()
            loss = (1 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * (1 - ssim(img, gt))
            if cfg.strategy == "mcmc":
                loss = loss + cfg.mcmc_opacity_reg * torch.sigmoid(params["opacities"]).mean()
                loss = loss + cfg.mcmc_scale_reg * torch.exp(params["scales"]).mean()
            loss.backward()
            for o in optimizers.values():
                o.step()
                o.zero_grad(set_to_none=True)
            strategy_post_backward(strategy, params, optimizers, state, step, info, means_lr)
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                with torch.no_grad():
                    bar.update(
                        done, float(loss), float(psnr(img.detach().clamp(0, 1), gt)), len(params["means"])
                    )
            if done in eval_at:
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)
                elapsed += time.perf_counter() - t0
                evaluations.append(
                    _save_eval(out, params, capture, render, sh_degree, dev, done, elapsed, cfg)
                )
                write_report(out, _report(path, cfg, dev, capture, params, evaluations, elapsed, done))
                log(f"step {done}: test PSNR {evaluations[-1]['psnr']}, SSIM {evaluations[-1]['ssim']}")
                t0 = time.perf_counter()
            if on_step is not None:
                on_step(done)
            if cfg.checkpoint_every > 0 and done % cfg.checkpoint_every == 0 and done < cfg.steps:
                now = elapsed + time.perf_counter() - t0
                extra = {"config": cfg.to_json(), "elapsed_s": now, "evaluations": evaluations}
                save_checkpoint(
                    out, step=done, params=params, optimizers=optimizers, strategy_state=state, extra=extra
                )
    finally:
        bar.close()
    report = _report(path, cfg, dev, capture, params, evaluations, elapsed, cfg.steps)
    write_report(out, report)
    last = out / f"test_views_{cfg.steps}.png"
    if last.is_file():
        shutil.copyfile(last, out / "test_views.png")
    (out / CHECKPOINT).unlink(missing_ok=True)
    if (out / CHECKPOINT).parent.is_dir() and not any((out / CHECKPOINT).parent.iterdir()):
        (out / CHECKPOINT).parent.rmdir()
    return report


def _report(
    path: str | Path,
    cfg: TrainConfig,
    dev: torch.device,
    capture: Capture,
    params: torch.nn.ParameterDict,
    evaluations: list[dict[str, Any]],
    elapsed: float,
    done: int,
) -> dict[str, Any]:
    """The content of ``train.json`` after ``done`` steps (rewritten at every evaluation)."""
    return {
        "source": str(Path(path).resolve()),
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "renderer": "gsplat" if dev.type == "cuda" else "torch",
        "strategy": cfg.strategy if dev.type == "cuda" else "simple (CPU)",
        "steps": done,
        "complete": done == cfg.steps,
        "train_time_s": elapsed,
        "steps_per_s": done / elapsed if elapsed > 0 else None,
        "peak_memory_gib": torch.cuda.max_memory_allocated(dev) / _GIB if dev.type == "cuda" else None,
        "num_gaussians": len(params["means"]),
        "num_train_views": len(capture.train),
        "num_test_views": len(capture.test),
        "resolution": sorted(
            {(int(w), int(h)) for w, h in zip(capture.cameras.width, capture.cameras.height, strict=True)}
        ),
        "psnr": evaluations[-1]["psnr"],
        "ssim": evaluations[-1]["ssim"],
        "evaluations": evaluations,
        "config": cfg.to_json(),
    }


def _save_eval(
    out: Path,
    params: torch.nn.ParameterDict,
    capture: Capture,
    render: _Renderer,
    sh_degree: int,
    dev: torch.device,
    step: int,
    elapsed: float,
    cfg: TrainConfig,
) -> dict[str, Any]:
    with torch.no_grad():
        scene = _as_scene(params).detached().to("cpu")
    ply = write_iteration(out, step, scene)
    summary, pairs = evaluate(params, capture, render, sh_degree, dev)
    write_contact_sheet(
        out / f"test_views_{step}.png", _sheet_rows(pairs, cfg.sheet_views), cfg.sheet_tile_width
    )
    peak = torch.cuda.max_memory_allocated(dev) / _GIB if dev.type == "cuda" else None
    return {
        "step": step,
        "ply": str(ply.relative_to(out)),
        "train_time_s": elapsed,
        "num_gaussians": len(params["means"]),
        "peak_memory_gib": peak,
        **summary,
    }


class _Bar:
    """A rich progress bar with loss, training PSNR and the Gaussian count (or nothing)."""

    def __init__(self, enabled: bool, total: int, start: int):
        self.progress = None
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

        from realm._progress import Progress

        self.progress = Progress(
            TextColumn("train"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[stats]}"),
        )
        self.progress.start()
        self.task = self.progress.add_task("train", total=total, completed=start, stats="")

    def update(self, done: int, loss: float, train_psnr: float, n: int) -> None:
        if self.progress is not None:
            stats = f"loss {loss:.4f}  PSNR {train_psnr:.2f}  {n} Gaussians"
            self.progress.update(self.task, completed=done, stats=stats)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
