"""The simulated models as a plugin of :mod:`realm.models`' registry (EVALUATION TOOLS).

:func:`register` adds the spec kind ``sim`` (``sim[:KEY=VALUE,...]``) for grounders, box segmenters and
mask sources, and ``sim-concept`` (``sim-concept[:KEY=VALUE,...]``, a box segmenter that answers concept
prompts too), all marked ``simulated``, and the ground-truth oracle of synthetic scenes. It is the entry
point ``realm.models: sim`` of realm's ``pyproject.toml`` and is also called when :mod:`realm.sim` is
imported, so the core (``models/``, ``field/``, ``agent/``) never imports this package: a spec
``sim:...`` reaches it through the registry.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._io import read_id_map, view_stem
from realm.errors import ConfigError, SceneFormatError
from realm.models import BuildContext, ModelSpec, register_ground_truth, register_model, spec_options
from realm.scene import GaussianScene

SYNTAX = "sim[:KEY=VALUE,...]"

GROUND_TRUTH_FILES = ("instances.json", "prompts.json", "gaussian_ids.npy", "split.json")
"""What a synthetic scene folder holds for simulated models (:func:`realm.sim.write_scene`)."""


def read_ground_truth(root: str | Path) -> Any:
    """The ground truth (:class:`realm.sim.GroundTruth`) of the synthetic scene at ``root``;
    :class:`ConfigError` naming what is absent."""
    from realm.sim._gt import load_ground_truth

    root = Path(root)
    missing = [n for n in GROUND_TRUTH_FILES if not (root / n).is_file()]
    if missing:
        raise ConfigError(
            f"simulated models need a synthetic scene's ground truth, and {root} lacks {', '.join(missing)}"
        )
    return load_ground_truth(root)


def ground_truth_oracle(
    root: str | Path, scene: GaussianScene, gaussian_ids: torch.Tensor | np.ndarray, *, backend: str = "auto"
) -> Any:
    """The oracle (:class:`realm.agent.GroundTruthOracle`) of the simulated models for the scene folder
    ``root``: it renders the folder's ``gt_source/`` (the source surfel scene of a trained-like or
    trained scene, :func:`realm.sim.ground_truth_source`) when there is one, else ``scene`` with its
    per-Gaussian ground-truth ids ``gaussian_ids`` (N,)."""
    from realm.agent import GroundTruthOracle
    from realm.scene import read_ply
    from realm.sim._trainlike import ground_truth_source

    src = ground_truth_source(root)
    if src is None:
        return GroundTruthOracle(scene, torch.as_tensor(gaussian_ids), backend=backend)
    ids = torch.as_tensor(np.load(src / "gaussian_ids.npy").astype(np.int64))
    return GroundTruthOracle(read_ply(src / "point_cloud.ply").to(scene.device), ids, backend=backend)


def scene_oracle(root: Path, scene: GaussianScene, *, backend: str = "auto") -> Any:
    """The registered ground-truth provider: the oracle of the synthetic scene at ``root``."""
    return ground_truth_oracle(root, scene, read_ground_truth(root).gaussian_ids, backend=backend)


def _grounder(ms: ModelSpec, ctx: BuildContext, *, ground_truth: Any = None, **options: Any) -> Any:
    from realm.sim._models import make_simulated_grounder

    if ground_truth is None and ctx.scene_root is not None and "instances" not in options:
        ground_truth = read_ground_truth(ctx.scene_root)
    if ground_truth is not None:
        options = {
            "instances": ground_truth.instances,
            "prompts": ground_truth.prompts,
            "set_queries": ground_truth.set_queries,
            **options,
        }
    if "instances" not in options or "prompts" not in options:
        raise ConfigError(
            f"grounder spec {ms.text!r}: a simulated grounder needs a synthetic scene's ground truth "
            "(ground_truth=, or instances= and prompts=)"
        )
    return make_simulated_grounder(ms.text, **options)


def _segmenter(ms: ModelSpec, ctx: BuildContext, **options: Any) -> Any:
    from realm.sim._models import make_simulated_segmenter

    return make_simulated_segmenter(ms.text, **options)


def _concept_segmenter(ms: ModelSpec, ctx: BuildContext, *, ground_truth: Any = None, **options: Any) -> Any:
    """The simulated concept segmenter, bound to the synthetic scene's prompt tables (``ground_truth=``,
    else the scene folder's)."""
    from realm.sim._concept import make_simulated_concept_segmenter

    if ground_truth is None and ctx.scene_root is not None:
        ground_truth = read_ground_truth(ctx.scene_root)
    if ground_truth is None:
        raise ConfigError(
            f"segmenter spec {ms.text!r}: a simulated concept segmenter needs a synthetic scene's ground truth"
        )
    return make_simulated_concept_segmenter(
        ms.text,
        instances=ground_truth.instances,
        prompts=ground_truth.prompts,
        set_queries=ground_truth.set_queries,
        **options,
    )


def _masks(ms: ModelSpec, ctx: BuildContext) -> Any:
    """Simulated SAM-like masks of the training views from ``gt_ids/`` (``realm field build --masks sim``)."""
    from realm.field import MaskSet
    from realm.sim._masks import SimMaskConfig, SimulatedMaskSource

    known = {f.name: type(f.default) for f in dataclasses.fields(SimMaskConfig)}
    opts = spec_options(ms, {"seed": int, **known}, "mask source")
    seed = int(opts.pop("seed", 0))
    gt_dir = Path(ctx.scene_root) / "gt_ids"
    if not gt_dir.is_dir():
        raise ConfigError(
            f"--masks sim needs ground truth, and {gt_dir} does not exist (only synthetic scenes have it)"
        )
    maps = {}
    for n in ctx.cameras.names:
        p = gt_dir / f"{view_stem(n)}.png"
        if not p.is_file():
            raise SceneFormatError(p, "ground-truth id map missing for this training view")
        maps[n] = lambda p=p: read_id_map(p)
    src = SimulatedMaskSource(maps, seed=seed, cfg=SimMaskConfig(**opts))
    return MaskSet(list(src), False, src.name)


def register() -> None:
    """Register the ``sim`` kind of every role and the synthetic scenes' ground truth."""
    register_model("grounder", "sim", _grounder, syntax=SYNTAX, simulated=True)
    register_model("segmenter", "sim", _segmenter, syntax=SYNTAX, simulated=True)
    register_model(
        "segmenter", "sim-concept", _concept_segmenter, syntax="sim-concept[:KEY=VALUE,...]", simulated=True
    )
    register_model("masks", "sim", _masks, syntax="sim[:seed=S,...]", simulated=True)
    register_ground_truth(scene_oracle)


def segmenter_for(grounder: str, segmenter: str | None) -> str:
    """The segmenter spec of a command line: ``segmenter`` when given, else the simulated one when the
    grounder is simulated (an explicit choice of simulation); a real grounder needs a real segmenter."""
    if segmenter:
        return segmenter
    from realm.models import is_simulated

    if not is_simulated(grounder):
        raise ConfigError("a real grounder needs a segmenter: pass --sam MODEL_DIR (a SAM or SAM2 folder)")
    return "sim"
