"""The Ray executor: each task is one Ray task that asks for the resources its device needs.

Ray is optional (``pip install 'realm-gs[ray]'``) and imported only when a RayExecutor is made. Every
node must be able to import the same realm (installed there, or the same checkout on PYTHONPATH) and
read the scene folders at the same paths (a shared file system); results come back to the driver as
data and the driver writes them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import Any

from realm.errors import ConfigError, DeviceError
from realm.exec._executor import Task, TaskOutcome, one_line_error, run_task

LOCAL_NODE_IP = "127.0.0.1"
"""Address of the local Ray that ``RayExecutor(None)`` starts."""


LOOPBACK_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch (read when ray is imported) that keeps every address of a single-node Ray on 127.0.0.1
(its default on Windows and macOS); set to 0 before a local Ray is started, unless already set."""


def import_ray(*, local_only: bool = False):
    """The ``ray`` module, or a ConfigError saying how to install it. ``local_only``: when ray is not
    imported yet, import it in loopback-only mode (a local Ray then binds 127.0.0.1 alone)."""
    import os
    import sys

    if local_only and "ray" not in sys.modules:
        os.environ.setdefault(LOOPBACK_ONLY_ENV, "0")
    try:
        import ray
    except ImportError as e:
        raise ConfigError(f"Ray is not installed ({e}); pip install 'realm-gs[ray]'") from None
    return ray


def _ray_task(task: Task, device: str, threads: int) -> TaskOutcome:
    """What a Ray worker runs: the task on its device (with ``threads`` torch threads when > 0)."""
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    return run_task(task, device)


class RayExecutor:
    """Runs each task as a Ray task, as many at once as the cluster's resources allow.

    ``address``: None starts a local Ray on this machine (bound to 127.0.0.1); 'auto' or HOST:PORT joins
    a running cluster. When Ray is already initialised in this process, that connection is used (and
    left open by :meth:`close`). A task on the CPU asks for ``cpus_per_task`` CPUs and runs with that
    many torch threads; a task on CUDA asks for ``1 / tasks_per_gpu`` GPU (device 'auto' means CUDA
    when the cluster has a GPU). ``retries``: times Ray reruns a task whose worker died (0: reported as
    failed)."""

    def __init__(
        self,
        address: str | None = None,
        *,
        cpus_per_task: float = 1.0,
        tasks_per_gpu: int = 1,
        retries: int = 0,
        local_cpus: int | None = None,
    ):
        ray = import_ray(local_only=address is None)
        self._ray = ray
        self.cpus_per_task, self.tasks_per_gpu, self.retries = cpus_per_task, tasks_per_gpu, retries
        self._owns = not ray.is_initialized()
        if self._owns:
            kw: dict[str, Any] = {"logging_level": logging.WARNING, "include_dashboard": False}
            try:
                if address is None:
                    ray.init(num_cpus=local_cpus, _node_ip_address=LOCAL_NODE_IP, **kw)
                else:
                    ray.init(address=address, **kw)
            except Exception as e:  # noqa: BLE001 - Ray raises many kinds (no cluster, auth, version)
                where = "a local Ray" if address is None else f"the Ray cluster at {address!r}"
                raise ConfigError(f"could not start or join {where}: {one_line_error(e)}") from None
        res = ray.cluster_resources()
        self.cluster_gpus = float(res.get("GPU", 0.0))
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        self.name = (
            f"ray ({nodes} node{'s' * (nodes != 1)}, {res.get('CPU', 0):g} CPUs, {self.cluster_gpus:g} GPUs)"
        )
        self._remote = ray.remote(_ray_task)

    def placement(self, device: str) -> tuple[str, float, float]:
        """(device the task runs on, CPUs, GPUs) that a task asking for ``device`` gets."""
        wants_gpu = device.startswith("cuda") or (device == "auto" and self.cluster_gpus > 0)
        if not wants_gpu:
            if device not in ("auto", "cpu"):
                raise ConfigError(f"device {device!r}: choose 'auto', 'cpu' or 'cuda[:i]'")
            return "cpu", self.cpus_per_task, 0.0
        if self.cluster_gpus <= 0:
            raise DeviceError(f"device {device!r} requested but the Ray cluster has no GPU")
        # Ray makes the task's GPU its only visible one: it is 'cuda' there, whatever index was asked
        return "cuda", self.cpus_per_task, 1.0 / self.tasks_per_gpu

    def map(self, tasks: Iterable[Task]) -> Iterator[TaskOutcome]:
        ray = self._ray
        pending: dict[Any, str] = {}
        for task in tasks:
            device, cpus, gpus = self.placement(task.device)
            threads = max(1, int(cpus)) if device == "cpu" else 0
            ref = self._remote.options(
                name=f"realm:{task.key}", num_cpus=cpus, num_gpus=gpus, max_retries=self.retries
            ).remote(task, device, threads)
            pending[ref] = task.key
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    key = pending.pop(ref)
                    try:
                        yield ray.get(ref)
                    except ray.exceptions.RayError as e:  # the worker or its node died, or it was cancelled
                        yield TaskOutcome(key, error=f"Ray task lost: {one_line_error(e)}")
        finally:
            for ref in pending:  # the caller stopped early (an interrupt): do not leave work queued
                ray.cancel(ref)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
