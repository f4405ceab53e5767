"""The dataset side of ``realm eval`` and ``realm field build``: PATH is a dataset root (a folder of
scene folders, or a list file), each scene one task of the chosen executor (realm.exec)."""

from __future__ import annotations

from pathlib import Path

from realm.errors import RealmError
from realm.exec import ExecConfig, make_executor, run_eval_dataset, run_field_dataset


def _run(cmd: str, root: Path, out: Path, ex: ExecConfig, fn, **kw):
    """``fn(root, out, executor=..., log=..., progress=..., **kw)`` on the executor ``ex`` names, with
    its log lines and progress on stderr."""
    from rich.console import Console

    con = Console(stderr=True)

    def log(msg: str) -> None:
        con.print(msg, highlight=False, markup=False)

    with make_executor(ex) as executor:
        log(f"realm {cmd}: dataset {root} -> {out} ({executor.name})")
        return fn(root, out, executor=executor, log=log, progress=con.is_terminal, **kw)


def _failed(cmd: str, run) -> int:
    """Exit status of a dataset command: 0, or a RealmError naming the failed scenes (a rerun resumes)."""
    if not run.failed:
        return 0
    names = ", ".join(s.name for s in run.failed)
    raise RealmError(
        f"{len(run.failed)} of {len(run.scenes)} scenes failed ({names}); rerun `realm {cmd}` to resume"
    )


def eval_dataset(root: Path, *, out: Path, ex: ExecConfig, **kw) -> int:
    """``realm eval DATASET``; ``kw``: the options of :func:`realm.exec.run_eval_dataset`."""
    run = _run("eval", root, out, ex, run_eval_dataset, **kw)
    o = run.overall
    print(
        f"mIoU {100 * o['miou']:.2f}  mBIoU {100 * o['mbiou']:.2f}  (mean over "
        f"{len(run.scenes) - len(run.failed)} of {len(run.scenes)} scenes)"
    )
    if "set_miou" in o:
        print(
            f"set queries: mIoU (union) {100 * o['set_miou']:.2f}  precision {100 * o['set_precision']:.1f}  "
            f"recall {100 * o['set_recall']:.1f}; absent said not found {100 * o['set_absent_accuracy']:.1f}% "
            "(means over the scenes)"
        )
    print(f"wrote {out}/dataset.md and dataset.json")
    return _failed("eval", run)


def field_dataset(root: Path, *, out: Path, ex: ExecConfig, **kw) -> int:
    """``realm field build DATASET``; ``kw``: the options of :func:`realm.exec.run_field_dataset`."""
    run = _run("field build", root, out, ex, run_field_dataset, **kw)
    for s in run.scenes:
        print(f"{s.name}: {s.status}" + (f": {s.error}" if s.error else ""))
    print(f"wrote {out}/fields.json")
    return _failed("field build", run)
