"""The viewer's only contact with the query agent: open it once, run a sentence, summarise the answer."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from realm.agent import Agent


@dataclass(frozen=True)
class TargetAnswer:
    """One object of a multi-target answer, as the panel lists it."""

    id: int
    """The identity field's id."""
    label: str
    """The label the grounder gave it most often."""
    explanation: str
    """The grounder's rationale of its first box naming it."""
    votes: int
    """Views whose answer named it."""
    shown: int
    """Views asked that show it."""
    gaussians: int
    """Gaussians in its refined 3D mask."""


@dataclass(frozen=True)
class Answer:
    """A query's answer as the panel shows it."""

    query: str
    found: bool
    mask3d: np.ndarray
    """(N,) bool Gaussians of the answer (all False when not found)."""
    target_id: int | None
    label: str
    """The grounder's label of the object (from the view that agreed with the vote)."""
    explanation: str
    """The grounder's rationale in that view."""
    votes: dict[int, int]
    """Per-id votes of the views."""
    message: str
    """Why nothing was found (empty when found)."""
    seconds: float
    simulated: bool
    """True when the 2D models are simulated evaluation tools."""
    targets: tuple[TargetAnswer, ...] = ()
    """A multi-target query's objects, most votes first (empty for a single-object query or when
    nothing was found); ``mask3d`` is then their union."""
    mode: str = "one"
    """'one' (the single-object path) or 'many' (set voting): which path answered."""


def open_agent(
    path: str | Path, field: str | Path, *, mllm: str = "sim", sam: str | None = None, **options: Any
) -> Agent:
    """Open the scene, the identity field and the 2D models for queries: ``mllm`` and ``sam`` are the
    grounder and segmenter specs; ``options`` (model, api_key_env, cfg, device, backend) go to
    :class:`realm.Agent`."""
    from realm.agent import Agent
    from realm.sim import segmenter_for

    return Agent(path, field, grounder=mllm, segmenter=segmenter_for(mllm, sam), **options)


def ask(
    agent: Agent, query: str, on_stage: Callable[[str], None] | None = None, *, targets: str = "one"
) -> Answer:
    """Run ``query`` through the global-to-local agent opened by :func:`open_agent`; ``targets`` is
    :meth:`realm.Agent.query`'s: 'one', 'many' (every object the sentence names, or not found) or
    'auto'."""
    from realm.agent import SetQueryResult

    t0 = time.perf_counter()
    r = agent.query(query, on_stage=on_stage, targets=targets)  # type: ignore[arg-type]  # checked there
    if isinstance(r, SetQueryResult):
        return _set_answer(agent, query, r, time.perf_counter() - t0)
    label = explanation = ""
    agreeing = [a for a in r.global_answers + r.local_answers if r.found and a.target_id == r.target_id]
    for a in agreeing or r.global_answers:
        if a.grounding.label or a.grounding.explanation:
            label, explanation = a.grounding.label or "", a.grounding.explanation or ""
            break
    return Answer(
        query=query,
        found=bool(r.found),
        mask3d=np.asarray(r.mask3d, bool),
        target_id=r.target_id,
        label=label,
        explanation=explanation,
        votes={int(k): int(v) for k, v in r.votes.items()},
        message=r.message,
        seconds=time.perf_counter() - t0,
        simulated=bool(agent.simulated),
    )


def _set_answer(agent: Agent, query: str, r: Any, seconds: float) -> Answer:
    """The panel's form of a :class:`realm.agent._set_query.SetQueryResult`."""
    targets = tuple(
        TargetAnswer(
            id=int(t.id),
            label=t.label,
            explanation=t.explanation,
            votes=int(t.votes),
            shown=int(t.shown),
            gaussians=int(np.asarray(t.mask3d).sum()),
        )
        for t in r.targets
    )
    first = targets[0] if targets else None
    message = "" if r.found else (r.explanation or r.message.removeprefix("not found: "))
    return Answer(
        query=query,
        found=bool(r.found),
        mask3d=np.asarray(r.mask3d, bool),
        target_id=r.target_id,
        label=first.label if first else "",
        explanation=r.explanation,
        votes={int(k): int(v) for k, v in r.votes.items()},
        message=message,
        seconds=seconds,
        simulated=bool(agent.simulated),
        targets=targets,
        mode="many",
    )


def ground_truth_field(scene_dir: str | Path, out: str | Path) -> Path:
    """Write to ``out`` the identity field a synthetic scene's ground truth gives (one-hot features of
    ``gaussian_ids.npy``), so the viewer can be tried and timed with the SIMULATED models (evaluation
    tools) without training a field; returns ``out``."""
    import torch

    from realm.field import IdentityField
    from realm.sim import one_hot

    gt = torch.from_numpy(np.load(Path(scene_dir) / "gaussian_ids.npy").astype(np.int64))
    k = int(gt.max())
    IdentityField(
        one_hot(gt, k), 8.0 * torch.eye(k), torch.zeros(k), provenance={"source": "ground truth"}
    ).save(out)
    return Path(out)
