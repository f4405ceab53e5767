"""Three tiny synthetic scenes and the cheapest field / query settings, shared by the executor tests.

Every 2D model here is SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading the
scenes' ground truth. The scenes are far too small for good numbers; the tests compare numbers between
executors, which must agree exactly whatever they are.
"""

from __future__ import annotations

from pathlib import Path

SCENE_NAMES = ("scene_a", "scene_b", "scene_c")


def tiny_specs():
    from realm.agent._config import QueryConfig
    from realm.exec import EvalSpec, FieldSpec
    from realm.field import LiftConfig

    field = FieldSpec(masks="sim:seed=0", lift=LiftConfig(max_side=64))
    query = QueryConfig(steps=5, n_cluster=4, n_global=2, fallback_views=1, max_local_views=2, n_closeups=1)
    return field, EvalSpec(mllm="sim:p=0.3", kinds=("explicit",), query=query)


def write_tiny_dataset(root: Path, count: int = len(SCENE_NAMES)) -> Path:
    """``root`` with three scene folders (realm.sim's small preset, shrunk to 2 objects and 8 + 1 views;
    ``count``: the first that many only)."""
    from realm.sim import SynthConfig, generate_scene, write_scene

    for k, name in enumerate(SCENE_NAMES[:count]):
        cfg = SynthConfig.preset(
            "small",
            seed=k,
            num_objects=2,
            num_train_views=8,
            num_test_views=1,
            width=64,
            height=48,
            gaussians_per_object=300,
            floor_spacing=0.15,
            wall_spacing=0.25,
            furniture_spacing=0.08,
            num_lookalike_pairs=0,
            min_small_objects=0,
        )
        write_scene(generate_scene(cfg), root / name, device="cpu", render_backend="torch", progress=False)
    return root
