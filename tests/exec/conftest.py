"""Fixtures of the executor tests: a tiny three-scene dataset and its in-process (serial) evaluation."""

from __future__ import annotations

import pytest
from _exec_tiny import tiny_specs, write_tiny_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("exec_dataset"))


@pytest.fixture(scope="session")
def serial_run(tiny_dataset, tmp_path_factory):
    """The dataset evaluated in this process, one scene after another: (out folder, DatasetRun)."""
    from realm.exec import InProcessExecutor, run_eval_dataset

    field, spec = tiny_specs()
    out = tmp_path_factory.mktemp("exec_serial")
    run = run_eval_dataset(
        tiny_dataset,
        out,
        field_spec=field,
        spec=spec,
        executor=InProcessExecutor(),
        device="cpu",
        backend="torch",
        log=lambda s: None,
    )
    return out, run
