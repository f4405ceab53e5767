"""``realm bench``: benchmark suites (``realm bench accuracy``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm.bench._config import AccuracyConfig
from realm.exec import ExecConfig


def accuracy(
    *,
    out: Path = Path("bench_out"),
    quick: bool = False,
    cfg: AccuracyConfig = AccuracyConfig(),
    device: str = "auto",
    backend: str = "auto",
    progress: bool = True,
    threads: int = 0,
    ex: Annotated[ExecConfig, tyro.conf.OmitArgPrefixes] = ExecConfig(),
) -> int:
    """Accuracy suite: seeded synthetic scenes of varied difficulty, identity fields from SIMULATED masks,
    every query with the SIMULATED grounder/segmenter (evaluation tools that read ground truth and err at
    a documented rate, docs/SIMULATED_MODELS.md) at several MLLM error rates; the single-view baseline;
    the paper's ablations. Writes OUT/report.md, OUT/results.json and PNG plots (docs/BENCHMARKS.md).
    Each scene is one task: in this process, or with --ray [ADDRESS] a Ray task (several at once; the
    numbers are the same); OUT must be on a file system every Ray node sees.

    Args:
        out: output folder (scenes and fields already there with the same config are reused).
        quick: the CI-sized suite (one small scene, p in {0, 0.3}, three ablations; minutes on 2 CPU cores).
            --cfg.* options still apply on top of it (those set to a full-suite default are not seen).
        cfg: every size of the suite (defaults: the full suite, meant for a GPU).
        device: 'auto', 'cpu' or 'cuda'.
        backend: renderer backend: 'auto', 'torch' or 'gsplat'.
        progress: show rich progress bars.
        threads: torch CPU threads (0: torch's default). On a busy machine 1 avoids oversubscription.
    """
    import torch
    from rich.console import Console

    from realm.bench._accuracy import run_accuracy
    from realm.exec import make_executor

    if threads > 0:
        torch.set_num_threads(threads)
    if quick:
        cfg = AccuracyConfig.quick().with_overrides_of(cfg)
    con = Console()
    with make_executor(ex) as executor:
        res = run_accuracy(
            cfg, out, device=device, backend=backend, progress=progress, console=con, executor=executor
        )
    for row in res.plan.main:
        r = res.runs[row.run]
        con.print(
            f"{row.title:<22} p={row.p:<4g} mIoU {100 * r.miou:5.1f}  mBIoU {100 * r.mbiou:5.1f}  "
            f"(coarse {100 * r.coarse_miou:5.1f})",
            highlight=False,
        )
    return 0


COMMANDS = {"accuracy": accuracy}
