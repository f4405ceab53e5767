"""Benchmark suites. ``realm bench accuracy``: mIoU / mBIoU on seeded synthetic scenes with the
SIMULATED 2D models (evaluation tools reading ground truth, docs/SIMULATED_MODELS.md) at several MLLM
error rates, the single-view baseline and the paper's ablations (docs/BENCHMARKS.md)."""

from realm.bench._accuracy import (
    SIMULATED_NOTE,
    AccuracyResult,
    RunResult,
    SceneInfo,
    SceneRun,
    prepare_scene,
    run_accuracy,
    synth_config,
)
from realm.bench._config import ABLATIONS, SCENES, AccuracyConfig, Plan, RunSpec, SceneSpec, TableRow, plan
from realm.bench._report import write_report

__all__ = [
    "ABLATIONS",
    "SCENES",
    "SIMULATED_NOTE",
    "AccuracyConfig",
    "AccuracyResult",
    "Plan",
    "RunResult",
    "RunSpec",
    "SceneInfo",
    "SceneRun",
    "SceneSpec",
    "TableRow",
    "plan",
    "prepare_scene",
    "run_accuracy",
    "synth_config",
    "write_report",
]
