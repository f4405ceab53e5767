"""Where dataset-scale work runs: one task per scene, in this process or on a Ray cluster
(``pip install 'realm-gs[ray]'``; Ray is imported only when a RayExecutor is made).

``realm eval DATASET``, ``realm field build DATASET`` and ``realm bench accuracy`` take ``--ray`` (a
local Ray) or ``--ray ADDRESS`` (join a cluster); see the README section "Running a dataset on a cluster".
"""

from realm.exec._dataset import (
    DatasetRun,
    DatasetScene,
    EvalSpec,
    FieldSpec,
    SceneStatus,
    dataset_markdown,
    is_dataset_root,
    read_dataset_root,
    run_eval_dataset,
    run_field_dataset,
)
from realm.exec._executor import ExecConfig, Executor, InProcessExecutor, Task, TaskOutcome, make_executor


def __getattr__(name: str):
    if name == "RayExecutor":  # imported on first use: `import realm.exec` never imports ray
        from realm.exec._ray import RayExecutor

        return RayExecutor
    raise AttributeError(f"module 'realm.exec' has no attribute {name!r}")


__all__ = [
    "DatasetRun",
    "DatasetScene",
    "EvalSpec",
    "ExecConfig",
    "Executor",
    "FieldSpec",
    "InProcessExecutor",
    "RayExecutor",
    "SceneStatus",
    "Task",
    "TaskOutcome",
    "dataset_markdown",
    "is_dataset_root",
    "make_executor",
    "read_dataset_root",
    "run_eval_dataset",
    "run_field_dataset",
]
