"""Large synthetic scenes with ground truth, built in memory for the benchmarks (no images written).

:func:`build_big_scene` takes the procedural room of :func:`realm.sim.generate_scene` (a preset, with
as many train/test cameras as asked: the generator places them on its own orbit) and resamples its
Gaussians to an exact target count with :func:`resample_gaussians`:

* more Gaussians than the generator made: every Gaussian is replaced by ``r`` (= target / N, rounded
  per Gaussian) copies with the tangent standard deviations shrunk by ``f = sqrt(N / target)`` and
  offsets drawn in the Gaussian's tangent plane with variance ``(1 - f^2)`` times the original's, so
  the mixture of copies keeps the original surfel's covariance (the surface stays closed and the
  same shape); the normal (thinnest) axis, opacity, SH and ``instance_id`` are copied;
* fewer: a random subset, with the tangent standard deviations grown by ``sqrt(N / target)``.

Ground-truth id maps come from :class:`realm.agent.GroundTruthOracle` (one-hot instance features,
alpha-blended), rendered in batches of cameras.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm.render._projection import quat_to_rotmat
from realm.scene import Cameras, GaussianScene


@dataclass
class BigScene:
    """A benchmark scene and its ground truth."""

    scene: GaussianScene
    """Gaussians on the benchmark device; ``attributes["instance_id"]`` (N,) int64 ground truth."""
    train: Cameras
    test: Cameras
    instances: list[Any]
    """The generator's :class:`realm.sim.Instance` records (instance ``i`` has id ``i + 1``)."""
    prompts: dict[str, dict[str, list[str]]]
    """Object name -> {"explicit": [...], "implicit": [...]} (the generator's prompt table)."""
    source: str
    """How the scene was made (preset, generator Gaussian count, resampling), for the report."""
    seconds: float
    """Wall-clock seconds to generate and resample."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def gt_ids(self) -> torch.Tensor:
        return self.scene.attributes["instance_id"]

    @property
    def object_ids(self) -> list[int]:
        """Ids of the queryable objects (kind "object"), not the room or furniture."""
        return [int(i.id) for i in self.instances if i.kind == "object"]


def resample_gaussians(scene: GaussianScene, target: int, *, seed: int = 0) -> GaussianScene:
    """Exactly ``target`` Gaussians covering the same surfaces as ``scene`` (see the module docstring).

    Works on the scene's device; every attribute (e.g. ``instance_id``) follows its Gaussian.
    """
    n = scene.num_gaussians
    assert target >= 1 and n >= 1, (target, n)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    if target == n:
        return scene
    normal_axis = scene.log_scales.argmin(dim=1)  # (N,) the thinnest axis is the surfel normal
    tangent = torch.ones(n, 3, dtype=torch.bool, device=scene.device)
    tangent[torch.arange(n, device=scene.device), normal_axis] = False
    f = math.sqrt(n / target)  # tangent std factor (< 1: densify, > 1: thin out)
    if target < n:
        idx = torch.randperm(n, generator=gen)[:target].sort().values.to(scene.device)
        sub = scene.subset(idx)
        ls = sub.log_scales + math.log(f) * tangent[idx]
        return sub.replace(log_scales=ls, meta={**scene.meta, "resampled_from": n})
    idx = torch.arange(target, device=scene.device) % n  # each Gaussian floor/ceil(target / N) times
    sub = scene.subset(idx)
    tan = tangent[idx].to(scene.means.dtype)  # (T, 3)
    std = sub.scales * tan * math.sqrt(max(0.0, 1.0 - f * f))  # offset std along the local axes
    noise = torch.randn(target, 3, generator=gen).to(scene.device, scene.means.dtype)
    offset = torch.einsum("tij,tj->ti", quat_to_rotmat(sub.quats), noise * std)
    first = idx == torch.arange(target, device=scene.device)  # keep one copy at the original spot
    offset[first] = 0.0
    ls = sub.log_scales + math.log(f) * tan
    return sub.replace(means=sub.means + offset, log_scales=ls, meta={**scene.meta, "resampled_from": n})


def build_big_scene(
    num_gaussians: int | None,
    *,
    num_train: int,
    num_test: int,
    width: int,
    height: int,
    preset: str = "default",
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> BigScene:
    """The generator's ``preset`` room with ``num_train`` + ``num_test`` cameras of ``width`` x
    ``height``, resampled to exactly ``num_gaussians`` Gaussians (None: as generated) on ``device``."""
    from realm.sim import SynthConfig, generate_scene

    t0 = time.perf_counter()
    cfg = SynthConfig.preset(
        preset, seed=seed, num_train_views=num_train, num_test_views=num_test, width=width, height=height
    )
    synth = generate_scene(cfg)
    g = synth.gaussians
    g = g.replace(attributes={"instance_id": g.attributes["instance_id"].to(torch.int64)})
    n0 = g.num_gaussians
    num_gaussians = n0 if num_gaussians is None else num_gaussians
    scene = resample_gaussians(g.to(device), num_gaussians, seed=seed)
    _sync(scene.device)
    secs = time.perf_counter() - t0
    how = "densified" if num_gaussians > n0 else ("thinned" if num_gaussians < n0 else "as generated")
    return BigScene(
        scene=scene,
        train=synth.train_cameras,
        test=synth.test_cameras,
        instances=list(synth.instances),
        prompts=synth.prompts,
        source=f"realm.sim.generate_scene(preset={preset!r}, seed={seed}): {n0} Gaussians, {how} "
        f"to {num_gaussians}",
        seconds=secs,
    )


def render_gt_maps(
    scene: GaussianScene,
    cameras: Cameras,
    *,
    batch: int = 8,
    backend: str = "auto",
) -> list[np.ndarray]:
    """(H, W) int32 ground-truth id maps of ``cameras`` (one size) via GroundTruthOracle, ``batch`` at a time."""
    from realm.agent import GroundTruthOracle

    oracle = GroundTruthOracle(scene, scene.attributes["instance_id"], backend=backend)
    out: list[np.ndarray] = []
    for s in range(0, len(cameras), batch):
        out.extend(oracle.id_maps(cameras[s : s + batch]))
    return out


def write_json(path: Path, obj: Any) -> None:
    """The report as JSON (numpy scalars as numbers)."""

    def num(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(type(o).__name__)

    path.write_text(json.dumps(obj, indent=2, default=num) + "\n")


def finish_report(report: dict, *, t0: float, print_report, json_path: Path | None) -> int:
    """A benchmark's ending: ``report["wall_s"]`` since ``t0`` (perf_counter), the tables, the wall
    clock, and the report as JSON at ``json_path`` (None: none). Returns the exit status 0."""
    report["wall_s"] = time.perf_counter() - t0
    print_report(report)
    print(f"\nwall clock, everything: {report['wall_s']:.1f} s")
    if json_path is not None:
        write_json(json_path, report)
    return 0


def _sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


class Clock:
    """Wall-clock stage timer that synchronises CUDA before reading the clock."""

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str) -> _Stage:
        return _Stage(self, name)


class _Stage:
    def __init__(self, clock: Clock, name: str):
        self.clock, self.name = clock, name

    def __enter__(self) -> _Stage:
        _sync(self.clock.device)
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        _sync(self.clock.device)
        self.clock.seconds[self.name] = self.clock.seconds.get(self.name, 0.0) + time.perf_counter() - self.t0


def device_name(device: torch.device | str) -> str:
    """'NVIDIA H100 80GB HBM3 (torch 2.x, CUDA 13.0)' or 'cpu: <processor> (N torch threads)'."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return f"{torch.cuda.get_device_name(dev)} (torch {torch.__version__}, CUDA {torch.version.cuda})"
    proc = platform.processor() or platform.machine()
    return f"cpu: {proc} ({torch.get_num_threads()} torch threads, torch {torch.__version__})"


def resolve(device: str) -> torch.device:
    """'auto' -> cuda when available, else cpu."""
    from realm._util import resolve_device

    return resolve_device(device)


def render_backend(backend: str, device: torch.device) -> str:
    """The backend ``render`` will use; warns on stderr when a CUDA run falls back to the torch reference
    (gsplat not importable: e.g. ``PYTHONPATH=src`` replaced the PYTHONPATH that .gpu/setup.sh set)."""
    import sys

    from realm.render._api import resolve_backend

    name = resolve_backend(backend, device)
    if device.type == "cuda" and name != "gsplat":
        print(
            "WARNING: rendering on CUDA with the pure-PyTorch reference backend (gsplat not importable); "
            "timings are not representative. Use PYTHONPATH=src:$PYTHONPATH after sourcing .gpu/setup.sh.",
            file=sys.stderr,
        )
    return name


def print_table(
    title: str, rows: list[tuple[str, ...]], header: tuple[str, ...] = ("stage", "seconds")
) -> None:
    """A Markdown table: first column left-aligned, the others right-aligned."""
    print(f"\n{title}\n\n| " + " | ".join(header) + " |\n|---|" + "---:|" * (len(header) - 1))
    for r in rows:
        print("| " + " | ".join(r) + " |")
