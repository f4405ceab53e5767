"""``realm eval``: run and score every query of a dataset (LERF-Mask protocol)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import tyro

from realm.agent._config import QueryConfig
from realm.agent._sets import SetConfig
from realm.exec import ExecConfig
from realm.field._config import LiftConfig


def eval_cmd(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    field: Path | None = None,
    mllm: str = "sim",
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    prompts: Path | None = None,
    kind: Literal["all", "explicit", "implicit"] = "all",
    out: Path = Path("eval_out"),
    cfg: QueryConfig = QueryConfig(),
    set_queries: bool = False,
    sets: SetConfig = SetConfig(),
    device: str = "auto",
    backend: str = "auto",
    masks: str = "sim",
    lift: LiftConfig = LiftConfig(),
    ex: Annotated[ExecConfig, tyro.conf.OmitArgPrefixes] = ExecConfig(),
) -> int:
    """Run every query of the dataset at PATH (LERF-Mask or 3D-OVS layout, or a realm synthetic scene),
    score the rendered 3D masks on its test views (mIoU, mBIoU) and write eval.md + eval.json.

    PATH may also be a dataset root (a folder of scene folders, or a .txt list of them): each scene is
    one task (in this process, or on Ray with --ray [ADDRESS]) that builds the scene's field (unless
    FIELD/<scene> holds a current one) and runs its queries; OUT gets scenes/<scene>/eval.json and the
    dataset table dataset.md / dataset.json; a rerun resumes with the scenes not yet done.

    Args:
        path: dataset scene folder (with the 3DGS PLY, cameras, test masks), or a dataset root.
        field: identity field folder (a dataset root: the folder of per-scene fields, default OUT/fields).
        mllm: 'sim[:p=..]' (simulated, synthetic scenes only), an OpenAI-compatible base URL, or 'qwen:DIR'.
        model: model name for an HTTP grounder.
        sam: 'sim' or a SAM/SAM2 folder.
        api_key_env: environment variable holding the API key (never printed).
        prompts: prompt file (object -> queries); default: the dataset's prompts.json / object_dict.json.
        kind: which queries to run.
        out: output folder.
        masks: a dataset root: mask source of the fields it builds (see ``realm field build``).
        lift: a dataset root: the lifting of the fields it builds.
        set_queries: also run the scene's set queries (queries.json of a realm synthetic scene: several
            objects, look-alike pairs, absent objects) with --targets many, and score them (union-mask
            mIoU, per-target IoU, target-set precision / recall, absent queries said "not found"); for a
            dataset root, every scene's, with their means in the dataset table.
        sets: the set rule of the set queries.
    """
    from rich.console import Console

    from realm.cli._query import open_agent
    from realm.errors import ConfigError
    from realm.eval._datasets import read_dataset
    from realm.eval._runner import evaluate, write_eval
    from realm.exec import EvalSpec, FieldSpec, is_dataset_root

    kinds = ("explicit", "implicit") if kind == "all" else (kind,)
    if is_dataset_root(path):
        from realm.cli._dataset import eval_dataset

        if prompts is not None:
            raise ConfigError("--prompts names one scene's prompts; a dataset's scenes use their own")
        spec = EvalSpec(
            mllm=mllm,
            model=model,
            sam=sam,
            api_key_env=api_key_env,
            kinds=kinds,
            query=cfg,
            set_queries=set_queries,
            sets=sets,
        )
        fspec = FieldSpec(masks=masks, lift=lift)
        return eval_dataset(
            path, out=out, ex=ex, fields=field, spec=spec, field_spec=fspec, device=device, backend=backend
        )
    if field is None:
        raise ConfigError("--field FOLDER is needed (the scene's identity field)")
    if ex.ray is not None:
        raise ConfigError(f"{path}: --ray runs the scenes of a dataset root; this is one scene")
    con = Console(stderr=True)
    ds = read_dataset(path, prompts=prompts)
    s = open_agent(con, path, field, mllm, sam, model, api_key_env, cfg, device, backend)
    with con.status("evaluating") as st:

        def on_query(k: int, n: int, q: str) -> None:
            if con.is_terminal:
                st.update(f"query {k + 1}/{n}: {q}")
            else:  # a log file or pipe sees no spinner: one line per query instead
                con.print(f"query {k + 1}/{n}: {q}", highlight=False, markup=False)

        run = evaluate(s, ds, kinds=kinds, on_query=on_query)
        set_run = None
        if set_queries:
            from realm.eval._runner import evaluate_set_queries
            from realm.sim import read_ground_truth

            sq = read_ground_truth(path).set_queries
            if not sq:
                raise ConfigError(
                    f"{path}: no set queries (queries.json); write the scene with `realm synth`"
                )
            set_run = evaluate_set_queries(s, ds, sq, sets=sets, on_query=on_query)
    write_eval(
        run,
        out,
        title=f"realm eval: {Path(path).name}",
        extra={
            "models": {"grounder": s.grounder.name, "segmenter": s.segmenter.name, "simulated": s.simulated}
        },
        sets=set_run,
    )
    if set_run is not None:
        t = set_run.table
        print(
            f"set queries: mIoU (union) {100 * t.miou:.2f}  precision {100 * t.precision:.1f}  recall "
            f"{100 * t.recall:.1f} ({t.n_present} queries); absent said not found {100 * t.absent_accuracy:.1f}% "
            f"({t.n_absent} queries)"
        )
    print(
        f"mIoU {100 * run.table.miou:.2f}  mBIoU {100 * run.table.mbiou:.2f}  ({len(run.queries)} queries, {len(ds.objects)} objects)"
    )
    print(f"wrote {out}/eval.md and eval.json")
    return 0
