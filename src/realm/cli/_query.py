"""``realm query``: a sentence -> a refined 3D mask."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import tyro

from realm.agent._config import QueryConfig
from realm.agent._sets import SetConfig

if TYPE_CHECKING:
    from rich.console import Console

    from realm.agent import Agent


def query(
    path: Annotated[Path, tyro.conf.Positional],
    sentence: Annotated[str, tyro.conf.Positional],
    /,
    *,
    field: Path,
    mllm: str = "sim",
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    out: Path = Path("query_out"),
    cfg: QueryConfig = QueryConfig(),
    targets: Literal["one", "many", "auto"] = "one",
    sets: SetConfig = SetConfig(),
    device: str = "auto",
    backend: str = "auto",
    route: Literal["auto", "concept", "mllm"] = "auto",
) -> int:
    """Ground SENTENCE in the 3DGS scene at PATH and write the 3D mask, the object PLY, overlays and result.json.

    Args:
        path: scene path.
        sentence: the query, explicit or implicit.
        field: identity field folder (from `realm field build`).
        mllm: 'sim[:p=0.3,seed=0]' (simulated grounder, synthetic scenes only), an OpenAI-compatible base URL, or 'qwen:DIR'.
        model: model name for an HTTP grounder (e.g. Qwen/Qwen2.5-VL-7B-Instruct).
        sam: segmenter: 'sim', 'sim-concept' (simulated, answers concept prompts too), a SAM/SAM2 model
            folder or 'sam3:DIR' (SAM 3: tracker for boxes, detector for concept prompts); default 'sim'
            with a simulated grounder.
        api_key_env: environment variable holding the API key (never printed).
        out: output folder.
        targets: 'one' (the single-object path), 'many' (every object the sentence names, or "not
            found": set voting over views; target_masks.npy holds each target), 'auto' ('many' when the
            sentence asks for several: all, every, both, a number, "and").
        sets: the set rule of --targets many (votes / views showing an id).
        route: 'auto' (explicit noun phrases such as "the red mug" go to the concept segmenter when --sam
            answers concept prompts, with no MLLM call; sentences that need reasoning go to the MLLM),
            'concept' or 'mllm' (force a path). result.json's "route" says which path answered.
    """
    from rich.console import Console

    from realm.agent._output import write_query_outputs
    from realm.agent._set_query import SetQueryResult

    con = Console(stderr=True)
    with con.status("opening scene, field and models") as status:
        s = open_agent(con, path, field, mllm, sam, model, api_key_env, cfg, device, backend)
        r = s.query(sentence, on_stage=lambda st: status.update(st), targets=targets, sets=sets, route=route)
    write_query_outputs(
        s.engine,
        r,
        out,
        extra={
            "models": {"grounder": s.grounder.name, "segmenter": s.segmenter.name, "simulated": s.simulated}
        },
    )
    t = r.timings
    if isinstance(r, SetQueryResult) and r.found:
        print(f"{len(r.targets)} target(s): {int(r.mask3d.sum())} Gaussians in all")
        for tg in r.targets:
            print(
                f"  id {tg.id} {tg.label!r}: {int(tg.mask3d.sum())} Gaussians, voted in {tg.votes} of "
                f"{tg.shown} views showing it"
            )
    elif r.found:
        print(
            f"target id {r.target_id}: {int(r.mask3d.sum())} Gaussians (coarse {int(r.coarse_mask3d.sum())}); votes {r.votes}"
        )
    else:
        print(r.message if r.message.startswith("not found") else f"not found: {r.message}")
    acc = r.accounting
    print(
        f"route: {r.route} ({r.route_reason}); {acc.get('mllm_calls', 0)} MLLM calls in "
        f"{acc.get('mllm_rounds', 0)} rounds, {acc.get('sam_calls', 0)} segmenter calls"
    )
    print(
        f"time: total {t['total']:.2f}s = MLLM {t['mllm_total']:.2f}s + SAM {t['sam_total']:.2f}s + ours {t['ours_total']:.2f}s"
    )
    print(f"wrote {out}")
    return 0


def open_agent(
    con: Console,
    path: Path,
    field: Path,
    mllm: str,
    sam: str | None,
    model: str | None,
    api_key_env: str,
    cfg: QueryConfig,
    device: str,
    backend: str,
) -> Agent:
    """``realm.Agent`` from the command-line options shared by query, eval and lmseg (``--mllm`` is the
    grounder spec, ``--sam`` the segmenter spec); says on the console ``con`` when a model is SIMULATED."""
    from realm.agent import Agent
    from realm.sim import segmenter_for

    agent = Agent(
        path,
        field,
        grounder=mllm,
        segmenter=segmenter_for(mllm, sam),
        model=model,
        api_key_env=api_key_env,
        cfg=cfg,
        device=device,
        backend=backend,
    )
    if agent.simulated:
        con.print(
            "[yellow]using SIMULATED 2D models (evaluation tools reading ground truth): "
            f"{agent.grounder.name}, {agent.segmenter.name}"
        )
    return agent
