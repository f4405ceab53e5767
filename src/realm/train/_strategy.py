"""Densification, kept out of the training step: gsplat's strategies on CUDA, a small one on the CPU.

Every strategy has gsplat's shape -- ``initialize_state(scene_scale)``, ``step_pre_backward(params,
optimizers, state, step, info)``, ``step_post_backward(params, optimizers, state, step, info, lr)`` -- and
edits ``params`` (a ``torch.nn.ParameterDict``) and the Adam state of ``optimizers`` in place.

:class:`SimpleDensifier` (any device, used with realm's torch renderer) is a reduced DefaultStrategy:
every ``refine_every`` steps in ``[refine_start, refine_stop)`` it clones the small Gaussians and splits
the large ones (two samples of the Gaussian, scales / 1.6) among those whose mean screen-space gradient
exceeds ``grow_grad2d``, never past ``cap_max``; it prunes those below ``prune_opacity`` (and, after the
first opacity reset, those larger than ``prune_scale3d``); every ``reset_every`` steps it resets every
opacity to ``2 * prune_opacity``. Its random samples come from a generator seeded by (seed, step), so a
resumed run repeats an uninterrupted one exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from realm.errors import ConfigError
from realm.render import quat_to_rotmat
from realm.train._config import TrainConfig

SPLIT_SHRINK = 1.6
"""A split Gaussian's two children have its scales divided by this (3DGS's value)."""
SPLIT_CHILDREN = 2
"""Children per split Gaussian."""
_SEED_STRIDE = 1_000_003
"""Seed of step s's densification generator = seed * stride + s."""


def make_strategy(cfg: TrainConfig, device: torch.device) -> Any:
    """gsplat's DefaultStrategy / MCMCStrategy on CUDA, :class:`SimpleDensifier` elsewhere."""
    if device.type != "cuda":
        if cfg.strategy == "mcmc":
            raise ConfigError(
                "strategy 'mcmc' needs CUDA (gsplat's relocation kernel); use 'default' on the CPU"
            )
        return SimpleDensifier(cfg)
    from gsplat.strategy import DefaultStrategy, MCMCStrategy

    schedule = dict(
        refine_start_iter=cfg.refine_start, refine_stop_iter=cfg.refine_stop, refine_every=cfg.refine_every
    )
    if cfg.strategy == "mcmc":
        return MCMCStrategy(cap_max=cfg.cap_max, min_opacity=cfg.prune_opacity, **schedule)
    return DefaultStrategy(
        prune_opa=cfg.prune_opacity,
        grow_grad2d=cfg.grow_grad2d,
        grow_scale3d=cfg.grow_scale3d,
        prune_scale3d=cfg.prune_scale3d,
        reset_every=cfg.reset_every,
        **schedule,
    )


def _is_mcmc(strategy: Any) -> bool:
    """True for gsplat's MCMCStrategy (by type; gsplat is imported only when a strategy is not realm's)."""
    if isinstance(strategy, SimpleDensifier):
        return False
    from gsplat.strategy import MCMCStrategy

    return isinstance(strategy, MCMCStrategy)


def initial_state(strategy: Any, params: Any, optimizers: dict, scene_scale: float) -> dict[str, Any]:
    """The strategy's running state (tensors on the parameters' device), after gsplat's sanity check."""
    if isinstance(strategy, SimpleDensifier):
        return strategy.initialize_state(scene_scale=scene_scale)
    strategy.check_sanity(params, optimizers)
    if _is_mcmc(strategy):
        state = strategy.initialize_state()
    else:
        state = strategy.initialize_state(scene_scale=scene_scale)
    dev = params["means"].device
    return {k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in state.items()}


def strategy_post_backward(
    strategy: Any, params: Any, optimizers: dict, state: dict, step: int, info: dict, lr: float
):
    """Call ``strategy.step_post_backward`` with the arguments its kind takes."""
    if isinstance(strategy, SimpleDensifier) or _is_mcmc(strategy):
        strategy.step_post_backward(params, optimizers, state, step, info, lr=lr)
    else:
        strategy.step_post_backward(params, optimizers, state, step, info, packed=False)


def replace_gaussians(
    params: Any, optimizers: dict, keep: Tensor, new: dict[str, Tensor] | None = None
) -> None:
    """Keep the Gaussians ``keep`` (bool (N,) or indices) and append ``new`` (per parameter (M, ...)),
    carrying the Adam moments of the kept ones and starting the new ones' at zero."""
    for name in list(params.keys()):
        old = params[name]
        added = new[name] if new is not None else old.data[:0]
        p = torch.nn.Parameter(
            torch.cat([old.data[keep], added.to(old.dtype)]), requires_grad=old.requires_grad
        )
        opt = optimizers[name]
        st = opt.state.pop(old, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in st:
                st[key] = torch.cat([st[key][keep], torch.zeros_like(added)])
        for group in opt.param_groups:
            group["params"] = [p if q is old else q for q in group["params"]]
        if st:
            opt.state[p] = st
        params[name] = p


@dataclass
class SimpleDensifier:
    """The CPU densifier (see the module notes)."""

    cfg: TrainConfig

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        return {"grad2d": None, "count": None, "scene_scale": float(scene_scale)}

    def step_pre_backward(self, params: Any, optimizers: dict, state: dict, step: int, info: dict) -> None:
        info["means2d"].retain_grad()

    def step_post_backward(
        self, params: Any, optimizers: dict, state: dict, step: int, info: dict, lr: float = 0.0
    ) -> None:
        cfg = self.cfg
        if step >= cfg.refine_stop:
            return
        self._accumulate(params, state, info)
        if step > cfg.refine_start and step % cfg.refine_every == 0:
            self._grow(params, optimizers, state, step)
            self._prune(params, optimizers, state, step)
            n = params["means"].shape[0]
            state["grad2d"] = torch.zeros(n, device=params["means"].device)
            state["count"] = torch.zeros(n, device=params["means"].device)
        if step > 0 and step % cfg.reset_every == 0:
            logit = math.log(2 * cfg.prune_opacity / (1 - 2 * cfg.prune_opacity))
            with torch.no_grad():
                params["opacities"].clamp_(max=logit)
            st = optimizers["opacities"].state.get(params["opacities"], {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in st:
                    st[key].zero_()

    def _accumulate(self, params: Any, state: dict, info: dict) -> None:
        grad = info["means2d"].grad  # (C, N, 2) pixels
        if grad is None:
            return
        g = grad.detach().clone()
        g[..., 0] *= info["width"] / 2.0  # to gsplat's NDC units, which the thresholds are in
        g[..., 1] *= info["height"] / 2.0
        radii = info["radii"]
        vis = (radii > 0).all(-1) if radii.ndim == 3 else radii > 0  # (C, N)
        n = params["means"].shape[0]
        if state["grad2d"] is None or state["grad2d"].shape[0] != n:
            state["grad2d"] = torch.zeros(n, device=g.device)
            state["count"] = torch.zeros(n, device=g.device)
        state["grad2d"] += (g.norm(dim=-1) * vis).sum(0)
        state["count"] += vis.sum(0).to(state["count"].dtype)

    def _grow(self, params: Any, optimizers: dict, state: dict, step: int) -> None:
        cfg = self.cfg
        if state["grad2d"] is None:
            return
        n = params["means"].shape[0]
        avg = state["grad2d"] / state["count"].clamp_min(1)
        high = avg > cfg.grow_grad2d
        budget = cfg.cap_max - n
        if budget <= 0 or not bool(high.any()):
            return
        if int(high.sum()) > budget:  # keep the steepest ones under the cap (a split adds one)
            order = torch.argsort(
                torch.where(high, avg, torch.full_like(avg, -1.0)), descending=True, stable=True
            )
            high = torch.zeros_like(high)
            high[order[:budget]] = True
        scale = torch.exp(params["scales"].data).amax(-1)
        small = scale <= cfg.grow_scale3d * state["scene_scale"]
        clone, split = high & small, high & ~small
        gen = torch.Generator(device="cpu").manual_seed(cfg.seed * _SEED_STRIDE + step)
        new: dict[str, list[Tensor]] = {k: [params[k].data[clone]] for k in params.keys()}
        if bool(split.any()):
            m = int(split.sum())
            s = torch.exp(params["scales"].data[split])  # (M, 3)
            rot = quat_to_rotmat(params["quats"].data[split])  # (M, 3, 3)
            noise = torch.randn(SPLIT_CHILDREN, m, 3, generator=gen).to(s.device)
            means = params["means"].data[split] + torch.einsum("mij,kmj->kmi", rot, noise * s)  # (2, M, 3)
            for k in params.keys():
                if k == "means":
                    new[k].append(means.reshape(-1, 3))
                elif k == "scales":
                    new[k].append(torch.log(s / SPLIT_SHRINK).repeat(SPLIT_CHILDREN, 1))
                else:
                    x = params[k].data[split]
                    new[k].append(x.repeat(SPLIT_CHILDREN, *([1] * (x.ndim - 1))))
        replace_gaussians(params, optimizers, ~split, {k: torch.cat(v) for k, v in new.items()})

    def _prune(self, params: Any, optimizers: dict, state: dict, step: int) -> None:
        cfg = self.cfg
        drop = torch.sigmoid(params["opacities"].data) < cfg.prune_opacity
        if step > cfg.reset_every:
            drop |= torch.exp(params["scales"].data).amax(-1) > cfg.prune_scale3d * state["scene_scale"]
        if bool(drop.all()):
            drop[torch.argmax(params["opacities"].data)] = False  # never prune the last Gaussian
        if bool(drop.any()):
            replace_gaussians(params, optimizers, ~drop)
