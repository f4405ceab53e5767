"""Where dataset-scale work runs: one task per scene, in this process or on Ray.

A :class:`Task` is a picklable call (a module-level function and its arguments) plus the device it
should run on; an executor runs tasks and yields one :class:`TaskOutcome` per task, in the order they
finish: the function's return value, or a one-line error when it raised or its worker was lost. A failed
task never stops the others. The executor places each task on a device and passes it as the function's
``device`` keyword argument.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

import tyro

from realm.errors import ConfigError, RealmError

MAX_ERROR_CHARS = 300
"""A task's error line is cut to this many characters."""


@dataclass(frozen=True)
class Task:
    """One unit of work (one scene): ``fn(*args, device=..., **kwargs)``, run where the executor puts it."""

    key: str
    """Unique name of the task (the scene's name); outcomes carry it."""
    fn: Callable[..., Any]
    """The work; a module-level function (Ray pickles it by reference), its result plain data."""
    args: tuple[Any, ...] = ()
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    device: str = "auto"
    """'auto', 'cpu' or 'cuda[:i]': what the task asks for (on Ray: a GPU, or CPUs)."""


@dataclass(frozen=True)
class TaskOutcome:
    """What became of one task."""

    key: str
    result: Any = None
    """The function's return value (None when it failed)."""
    error: str | None = None
    """One line saying why the task failed, or None."""
    wall_s: float = 0.0
    """Seconds the task ran (where it ran)."""

    @property
    def ok(self) -> bool:
        return self.error is None


class Executor(Protocol):
    """Runs tasks; ``map`` yields one outcome per task as each finishes (any order)."""

    name: str
    """Shown in logs and reports, e.g. 'in-process' or 'ray (2 nodes, 4 CPUs)'."""

    def map(self, tasks: Iterable[Task]) -> Iterator[TaskOutcome]: ...

    def close(self) -> None:
        """Release what the executor holds (a Ray connection it opened)."""

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc) -> None: ...


def one_line_error(exc: BaseException) -> str:
    """A one-line description of ``exc``: a RealmError's own message, else 'TypeName: first line'."""
    text = str(exc).strip().splitlines()
    first = text[0].strip() if text else ""
    line = first if isinstance(exc, RealmError) else f"{type(exc).__name__}: {first}".rstrip(": ")
    return line if len(line) <= MAX_ERROR_CHARS else line[: MAX_ERROR_CHARS - 3] + "..."


def run_task(task: Task, device: str) -> TaskOutcome:
    """Run ``task`` here on ``device``; an exception becomes the outcome's error line."""
    t0 = time.perf_counter()
    try:
        result = task.fn(*task.args, device=device, **task.kwargs)
    except Exception as e:  # noqa: BLE001 - a failed scene is reported, the others go on
        return TaskOutcome(task.key, error=one_line_error(e), wall_s=time.perf_counter() - t0)
    return TaskOutcome(task.key, result=result, wall_s=time.perf_counter() - t0)


class InProcessExecutor:
    """Runs every task in this process, one after another, on the device each asks for."""

    name = "in-process"

    def map(self, tasks: Iterable[Task]) -> Iterator[TaskOutcome]:
        for task in tasks:
            yield run_task(task, task.device)

    def close(self) -> None:
        pass

    def __enter__(self) -> InProcessExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class ExecConfig:
    """Where the scene tasks of a dataset run (``--ray`` options of ``realm eval``, ``realm field build``
    and ``realm bench accuracy``)."""

    ray: Annotated[tuple[str, ...] | None, tyro.conf.arg(metavar="[ADDRESS]")] = None
    """Run each scene as a Ray task: ``--ray`` alone starts a local Ray (127.0.0.1 only), ``--ray ADDRESS``
    joins a running cluster ('auto' or HOST:PORT of its head). Not given: every scene in this process."""
    cpus_per_task: float = 1.0
    """CPUs a scene task asks Ray for when it runs on the CPU (its torch threads too)."""
    tasks_per_gpu: int = 1
    """Scene tasks that share one GPU at once on Ray (each asks for 1/N of a GPU)."""
    retries: int = 0
    """Times Ray runs a task again whose worker died (0: it is reported failed; a rerun resumes it)."""
    local_cpus: int = 0
    """CPUs of the local Ray that ``--ray`` alone starts (0: every CPU of this machine)."""

    def __post_init__(self) -> None:
        if self.ray is not None and len(self.ray) > 1:
            raise ConfigError(f"--ray {' '.join(self.ray)}: give at most one ADDRESS")
        if self.cpus_per_task <= 0 or self.tasks_per_gpu < 1 or self.retries < 0 or self.local_cpus < 0:
            raise ConfigError(
                f"cpus_per_task={self.cpus_per_task} must be > 0, tasks_per_gpu={self.tasks_per_gpu} >= 1, "
                f"retries={self.retries} and local_cpus={self.local_cpus} >= 0"
            )

    @property
    def address(self) -> str | None:
        """The cluster to join (None: start a local Ray); meaningful only with ``ray`` set."""
        return self.ray[0] if self.ray else None


def make_executor(cfg: ExecConfig = ExecConfig()) -> Executor:
    """The executor ``cfg`` names: in-process, or a :class:`realm.exec.RayExecutor` (Ray imported only
    then). Use it as a context manager, or call ``close()``."""
    if cfg.ray is None:
        return InProcessExecutor()
    from realm.exec._ray import RayExecutor

    return RayExecutor(
        cfg.address,
        cpus_per_task=cfg.cpus_per_task,
        tasks_per_gpu=cfg.tasks_per_gpu,
        retries=cfg.retries,
        local_cpus=cfg.local_cpus or None,
    )
