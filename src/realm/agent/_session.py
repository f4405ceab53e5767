"""Opening everything a query needs from command-line specs: scene, field, models, ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from realm._util import resolve_device
from realm.agent._config import QueryConfig
from realm.agent._oracle import GroundTruthOracle
from realm.agent._query import QueryEngine
from realm.errors import ConfigError
from realm.field import IdentityField
from realm.field._build import split_cameras


def is_sim_spec(spec: str) -> bool:
    return spec == "sim" or spec.startswith("sim:")


@dataclass
class Session:
    """A loaded scene + field + 2D models, ready for queries."""

    engine: QueryEngine
    grounder: Any
    segmenter: Any
    root: Path
    simulated: bool
    """True when the 2D models are simulated (evaluation tools reading ground truth)."""
    test_cameras: Any = None


def read_ground_truth(root: Path):
    """(instances, prompts, per-Gaussian ids) of a synthetic scene; ConfigError when absent."""
    from realm.sim import load_ground_truth

    missing = [
        n
        for n in ("instances.json", "prompts.json", "gaussian_ids.npy", "split.json")
        if not (root / n).is_file()
    ]
    if missing:
        raise ConfigError(
            f"simulated models need a synthetic scene's ground truth, and {root} lacks {', '.join(missing)}"
        )
    gt = load_ground_truth(root)
    return gt.instances, gt.prompts, gt.gaussian_ids


def ground_truth_oracle(root: Path, scene, gids, *, device, backend: str = "auto") -> GroundTruthOracle:
    """The oracle of the simulated models: it renders the scene's ``gt_source/`` (the clean surfel scene
    of a trained-like or trained scene, :func:`realm.sim.ground_truth_source`) when there is one, else
    the scene itself with its per-Gaussian ground-truth ids."""
    import numpy as np

    from realm.scene import read_ply
    from realm.sim import ground_truth_source

    src = ground_truth_source(root)
    if src is None:
        return GroundTruthOracle(scene, gids, backend=backend)
    ids = np.load(src / "gaussian_ids.npy").astype(np.int64)
    return GroundTruthOracle(read_ply(src / "point_cloud.ply").to(device), ids, backend=backend)


def open_session(
    path: str | Path,
    field_path: str | Path,
    *,
    mllm: str = "sim",
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    cfg: QueryConfig = QueryConfig(),
    device: str = "auto",
    backend: str = "auto",
) -> Session:
    """Open the scene at ``path`` with the field at ``field_path`` and the 2D models named by
    ``mllm`` ('sim[:p=..,seed=..]', an OpenAI-compatible base URL, or 'qwen:DIR') and ``sam``
    ('sim', a SAM model folder, or None = 'sim' when the grounder is simulated)."""
    from realm.scene import load_scene

    loaded = load_scene(path)
    if loaded.gaussians is None:
        raise ConfigError(f"{path}: no 3DGS PLY found; queries need a trained 3DGS scene")
    dev = resolve_device(device)
    scene = loaded.gaussians.to(dev)
    field = IdentityField.load(field_path, device=dev)
    field.check_scene(scene, source=field_path)
    root = Path(loaded.root)
    train, test = split_cameras(loaded.cameras, root)
    sam = sam or ("sim" if is_sim_spec(mllm) else None)
    if sam is None:
        raise ConfigError("a real grounder needs a segmenter: pass --sam MODEL_DIR (a SAM or SAM2 folder)")
    simulated = is_sim_spec(mllm) or is_sim_spec(sam)
    oracle = None
    if simulated:
        from realm.sim import make_simulated_grounder, make_simulated_segmenter

        instances, prompts, gids = read_ground_truth(root)
        oracle = ground_truth_oracle(root, scene, gids, device=dev, backend=backend)
    if is_sim_spec(mllm):
        grounder = make_simulated_grounder(mllm, instances=instances, prompts=prompts)
    else:
        from realm.models import build_grounder

        grounder = build_grounder(mllm, model=model, api_key_env=api_key_env)
    if is_sim_spec(sam):
        segmenter = make_simulated_segmenter(sam)
    else:
        from realm.models import SamBoxSegmenter

        segmenter = SamBoxSegmenter(sam, device=str(dev))
    engine = QueryEngine(scene, field, train, cfg=cfg, backend=backend, oracle=oracle)
    return Session(engine, grounder, segmenter, root, simulated, test)


def run_query(
    scene_path: str | Path,
    query: str,
    *,
    field: str | Path,
    mllm: str = "sim",
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    cfg: QueryConfig = QueryConfig(),
    device: str = "auto",
    backend: str = "auto",
):
    """One-shot: open the scene, field and models, run ``query``, return the :class:`QueryResult`."""
    s = open_session(
        scene_path,
        field,
        mllm=mllm,
        model=model,
        sam=sam,
        api_key_env=api_key_env,
        cfg=cfg,
        device=device,
        backend=backend,
    )
    return s.engine.run(query, s.grounder, s.segmenter)
