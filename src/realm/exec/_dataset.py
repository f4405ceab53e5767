"""Dataset-scale ``realm eval`` and ``realm field build``: one executor task per scene.

A *dataset root* is a folder of scene folders, or a list file (``.txt``: one scene folder a line, relative
to the file's folder; blank lines and ``#`` comments skipped). Each scene is one task: its identity field
is built (unless a current one is there) and its queries run on the same worker; the task returns its
results as data and the driver writes them atomically::

    FIELDS/<scene>/field.json, tensors.pt, dataset_field.json   the field + what it was built from
    OUT/scenes/<scene>/eval.json, eval.md                       the scene's evaluation + its fingerprint
    OUT/dataset.json, OUT/dataset.md                            per-scene and overall mIoU / mBIoU

A scene whose task fails (bad data, a lost worker) is reported with a one-line error and the others go
on. A rerun reuses every scene whose saved result (or field) has the same fingerprint, so it resumes
with the scenes still missing.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from realm._runs import TaskBar, finite, load_result
from realm._util import file_sha256, write_bytes_atomic, write_json_atomic
from realm.errors import RealmError, SceneFormatError
from realm.eval import DatasetRun, SceneStatus, dataset_markdown, dataset_means, eval_summary
from realm.exec._executor import Executor, InProcessExecutor, Task, TaskOutcome, one_line_error

LIST_SUFFIXES = (".txt", ".lst")
"""A dataset root that is a file with one of these endings is a list of scene folders."""
FIELD_MARKER = "dataset_field.json"
"""File in a dataset scene's field folder: the fingerprint of what the field was built from."""
FIELD_FILES = ("field.json", "tensors.pt")
"""The files of an identity field that a task sends back to the driver."""
EVAL_DIR = "scenes"
"""Folder (in OUT) of the per-scene evaluations."""


# ----------------------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class DatasetScene:
    name: str
    """The scene folder's name (unique within the dataset)."""
    path: Path


def _looks_like_scene(folder: Path) -> bool:
    from realm.scene import find_cameras, find_gaussian_ply

    if any((folder / n).exists() for n in ("test_mask", "segmentations", "poses_bounds.npy")):
        return True
    try:
        return find_cameras(folder) is not None or find_gaussian_ply(folder) is not None
    except SceneFormatError:  # e.g. several PLY files: a scene all the same, its reader will say more
        return True


def is_dataset_root(path: str | Path) -> bool:
    """True for a list file, or a folder that is not a scene itself but holds scene folders."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in LIST_SUFFIXES
    if not path.is_dir() or _looks_like_scene(path):
        return False
    return any(p.is_dir() and _looks_like_scene(p) for p in path.iterdir())


def read_dataset_root(path: str | Path) -> list[DatasetScene]:
    """The scenes of a dataset root (sorted by name for a folder, in file order for a list file)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in LIST_SUFFIXES:
        scenes = []
        for k, raw in enumerate(path.read_text().splitlines()):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            p = Path(line) if Path(line).is_absolute() else path.parent / line
            if not p.is_dir():
                raise SceneFormatError(path, f"line {k + 1}: scene folder {line!r} does not exist")
            scenes.append(DatasetScene(p.resolve().name, p))
    elif path.is_dir():
        scenes = [
            DatasetScene(p.name, p) for p in sorted(path.iterdir()) if p.is_dir() and _looks_like_scene(p)
        ]
    else:
        raise SceneFormatError(path, "dataset root is neither a folder of scenes nor a list file (.txt)")
    if not scenes:
        raise SceneFormatError(path, "no scene folders in this dataset root")
    names = [s.name for s in scenes]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SceneFormatError(path, f"scene names {twice} appear twice (scene folders need distinct names)")
    return scenes


# ----------------------------------------------------------------------------------------- fields
@dataclass(frozen=True)
class FieldSpec:
    """How a dataset's missing identity fields are built (``realm field build`` options)."""

    masks: str = "sim"
    """Mask source: 'sim[:seed=S]' (SIMULATED, synthetic scenes only), 'sam:MODEL_DIR', or a folder."""
    lift: Any = None
    """LiftConfig (None: its defaults)."""

    def config(self):
        from realm.field import LiftConfig

        return self.lift or LiftConfig()


def _scene_sha(scene_dir: Path) -> str:
    from realm.scene import find_gaussian_ply

    ply = find_gaussian_ply(scene_dir)
    if ply is None:
        raise SceneFormatError(scene_dir, "no 3DGS PLY found; the identity field needs a trained 3DGS scene")
    return file_sha256(ply)


def field_fingerprint(scene_dir: str | Path, spec: FieldSpec) -> dict[str, Any]:
    """What a field built for ``scene_dir`` with ``spec`` depends on."""
    import realm

    fp = {"scene_sha256": _scene_sha(Path(scene_dir)), "masks": spec.masks, "realm": realm.__version__}
    return json.loads(json.dumps({**fp, "lift": asdict(spec.config())}))


def field_is_current(field_dir: Path, fingerprint: dict[str, Any]) -> bool:
    """The field at ``field_dir`` is complete and was built from ``fingerprint``."""
    marker = field_dir / FIELD_MARKER
    if not marker.is_file() or not all((field_dir / n).is_file() for n in FIELD_FILES):
        return False
    try:
        return json.loads(marker.read_text()) == fingerprint
    except (OSError, json.JSONDecodeError):
        return False


def write_field(field_dir: Path, files: dict[str, bytes], fingerprint: dict[str, Any]) -> None:
    """Write a task's field files into ``field_dir``, each atomically, the fingerprint marker last (so
    a field cut short is never taken as current)."""
    (field_dir / FIELD_MARKER).unlink(missing_ok=True)
    for name, data in files.items():
        write_bytes_atomic(field_dir / name, data)
    write_json_atomic(field_dir / FIELD_MARKER, fingerprint)


def _build_into(scene_dir: str, spec: FieldSpec, out: Path, *, device: str, backend: str) -> dict[str, Any]:
    from realm.field._build import build_field

    rep = build_field(
        scene_dir,
        spec.masks,
        out,
        lift=spec.config(),
        device=device,
        backend=backend,
        progress=False,
        log=lambda s: None,
    )
    return {
        "files": {n: (out / n).read_bytes() for n in FIELD_FILES},
        "num_ids": rep.num_ids,
        "num_views": rep.num_views,
        "quality": rep.quality,
        "timings_s": rep.timings,
    }


def field_task(scene_dir: str, *, spec: FieldSpec, backend: str = "auto", device: str = "auto") -> dict:
    """One scene of ``realm field build DATASET``: build its field in a temporary folder of the worker
    and return the files (plus its figures) as data."""
    with tempfile.TemporaryDirectory(prefix="realm-field-") as tmp:
        return _build_into(scene_dir, spec, Path(tmp) / "field", device=device, backend=backend)


@dataclass(frozen=True)
class EvalSpec:
    """The models and queries of ``realm eval DATASET`` (the single-scene command's options)."""

    mllm: str = "sim"
    model: str | None = None
    sam: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key, read on the worker (never sent with the task)."""
    kinds: tuple[str, ...] = ("explicit", "implicit")
    query: Any = None
    """QueryConfig (None: its defaults)."""
    set_queries: bool = False
    """Also run and score each scene's set queries (``queries.json`` of a realm synthetic scene)."""
    sets: Any = None
    """SetConfig of the set queries (None: its defaults)."""

    def query_config(self):
        from realm.agent import QueryConfig

        return self.query or QueryConfig()

    def set_config(self):
        from realm.agent import SetConfig

        return self.sets or SetConfig()


def eval_task(
    scene_dir: str,
    *,
    field_dir: str | None,
    field_spec: FieldSpec,
    spec: EvalSpec,
    backend: str = "auto",
    device: str = "auto",
) -> dict:
    """One scene of ``realm eval DATASET`` on one worker: build its identity field when ``field_dir`` is
    None, then run and score every query; return the evaluation (and any new field's files) as data."""
    from realm.agent import Agent
    from realm.eval import read_dataset
    from realm.eval._runner import evaluate
    from realm.sim import segmenter_for

    ds = read_dataset(scene_dir)  # first: a scene with bad annotations fails before its field is built
    with tempfile.TemporaryDirectory(prefix="realm-eval-") as tmp:
        built = None
        if field_dir is None:
            built = _build_into(scene_dir, field_spec, Path(tmp) / "field", device=device, backend=backend)
            field_dir = str(Path(tmp) / "field")
        s = Agent(
            scene_dir,
            field_dir,
            grounder=spec.mllm,
            segmenter=segmenter_for(spec.mllm, spec.sam),
            model=spec.model,
            api_key_env=spec.api_key_env,
            cfg=spec.query_config(),
            device=device,
            backend=backend,
        )
        run = evaluate(s, ds, kinds=spec.kinds)
        set_run = _set_queries(s, ds, scene_dir, spec) if spec.set_queries else None
    models = {"grounder": s.grounder.name, "segmenter": s.segmenter.name, "simulated": s.simulated}
    d = {**run.to_dict(), "models": models}
    md = run.to_markdown(f"realm eval: {Path(scene_dir).name}")
    if set_run is not None:
        d["set_queries"] = set_run.to_dict()
        md += "\n" + set_run.to_markdown()
    return {"eval": d, "markdown": md, "n_objects": len(ds.objects), "field": built}


def _set_queries(agent, ds, scene_dir: str, spec: EvalSpec):
    """The scene's set queries (``queries.json``) run and scored (:func:`realm.eval.evaluate_set_queries`)."""
    from realm.errors import ConfigError
    from realm.eval._runner import evaluate_set_queries
    from realm.sim import read_ground_truth

    queries = read_ground_truth(scene_dir).set_queries
    if not queries:
        raise ConfigError(f"{scene_dir}: no set queries (queries.json); write the scene with `realm synth`")
    return evaluate_set_queries(agent, ds, queries, cfg=spec.query_config(), sets=spec.set_config())


# ----------------------------------------------------------------------------------------- driver
def _drive(
    scenes: list[DatasetScene],
    tasks: dict[str, Task],
    executor: Executor,
    finish: Callable[[DatasetScene, TaskOutcome], dict[str, Any]],
    reused: dict[str, dict[str, Any]],
    failed: dict[str, str],
    log: Callable[[str], None],
    progress: bool,
) -> list[SceneStatus]:
    """Run ``tasks`` (scene name -> task) on ``executor``; ``finish`` writes a successful outcome and
    returns its summary. Scenes in ``reused`` (name -> summary) or ``failed`` (name -> error line, found
    before any task ran) are not run. Returns every scene's status, in dataset order."""
    by_name = {s.name: s for s in scenes}
    status: dict[str, SceneStatus] = {
        n: SceneStatus(n, str(by_name[n].path), "reused", summary=summary) for n, summary in reused.items()
    }
    for n in reused:
        log(f"scene {n}: reusing the saved result (same fingerprint)")
    for n, err in failed.items():
        status[n] = SceneStatus(n, str(by_name[n].path), "failed", error=err)
        log(f"scene {n}: FAILED: {err}")
    with TaskBar(progress, _console() if progress else None) as bar:
        t = bar.add(f"scenes ({executor.name})", len(tasks))
        for out in executor.map(tasks.values()):
            scene = by_name[out.key]
            if out.ok:
                try:
                    summary = finish(scene, out)
                except (OSError, ValueError, KeyError, TypeError) as e:
                    out = TaskOutcome(
                        out.key, error=f"writing its result: {one_line_error(e)}", wall_s=out.wall_s
                    )
            if out.ok:
                status[out.key] = SceneStatus(
                    out.key, str(scene.path), "done", summary=summary, wall_s=out.wall_s
                )
                log(f"scene {out.key}: done in {out.wall_s:.1f} s")
            else:
                status[out.key] = SceneStatus(
                    out.key, str(scene.path), "failed", error=out.error, wall_s=out.wall_s
                )
                log(f"scene {out.key}: FAILED: {out.error}")
            bar.update(t, advance=1)
    return [status[s.name] for s in scenes]


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _field_summary(meta: dict[str, Any]) -> dict[str, Any]:
    """What fields.json shows of a field (from its field.json)."""
    prov = meta.get("provenance", {})
    quality = prov.get("quality") or {}
    return {
        "num_ids": meta.get("num_ids"),
        "num_gaussians": meta.get("num_gaussians"),
        "train_views": len(prov.get("train_views") or []),
        "held_out_iou": quality.get("best_match_iou_mean"),
    }


def run_field_dataset(
    root: str | Path,
    fields: str | Path,
    *,
    spec: FieldSpec = FieldSpec(),
    executor: Executor | None = None,
    device: str = "auto",
    backend: str = "auto",
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> DatasetRun:
    """Build the identity field of every scene of the dataset at ``root`` into ``fields/<scene>/`` (one
    task per scene; current fields are kept). Writes ``fields/fields.json`` with every scene's status."""
    scenes = read_dataset_root(root)
    fields = Path(fields)
    executor = executor or InProcessExecutor()
    fps, reused, failed, tasks = {}, {}, {}, {}
    for s in scenes:
        try:
            fp = fps[s.name] = field_fingerprint(s.path, spec)
        except (RealmError, OSError) as e:  # e.g. no 3DGS PLY: this scene fails, the others go on
            failed[s.name] = one_line_error(e)
            continue
        if field_is_current(fields / s.name, fp):
            reused[s.name] = _field_summary(json.loads((fields / s.name / "field.json").read_text()))
        else:
            tasks[s.name] = Task(
                s.name, field_task, (str(s.path),), {"spec": spec, "backend": backend}, device=device
            )

    def finish(scene: DatasetScene, out: TaskOutcome) -> dict[str, Any]:
        r = out.result
        write_field(fields / scene.name, r["files"], fps[scene.name])
        return _field_summary(json.loads(r["files"]["field.json"]))

    statuses = _drive(scenes, tasks, executor, finish, reused, failed, log, progress)
    run = DatasetRun(statuses, executor.name)
    write_json_atomic(fields / "fields.json", run.to_dict())
    return run


def _eval_fingerprint(scene: DatasetScene, field_fp: dict[str, Any], spec: EvalSpec) -> dict[str, Any]:
    prompts = [scene.path / n for n in ("prompts.json", "object_dict.json") if (scene.path / n).is_file()]
    d = {
        "field": field_fp,
        "mllm": spec.mllm,
        "model": spec.model,
        "sam": spec.sam,
        "kinds": list(spec.kinds),
        "query": asdict(spec.query_config()),
        "prompts_sha256": file_sha256(prompts[0]) if prompts else None,
    }
    if spec.set_queries:  # absent otherwise, so that fingerprints of plain runs stay as they were
        sq = scene.path / "queries.json"
        d["set_queries"] = {
            "sets": asdict(spec.set_config()),
            "queries_sha256": file_sha256(sq) if sq.is_file() else None,
        }
    return json.loads(json.dumps(d))


def run_eval_dataset(
    root: str | Path,
    out: str | Path,
    *,
    fields: str | Path | None = None,
    field_spec: FieldSpec = FieldSpec(),
    spec: EvalSpec = EvalSpec(),
    executor: Executor | None = None,
    device: str = "auto",
    backend: str = "auto",
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> DatasetRun:
    """Evaluate every scene of the dataset at ``root`` (one task per scene: its field, built when
    ``fields/<scene>`` has none that is current, then its queries) and write the per-scene results and
    the dataset table under ``out`` (see the module notes). ``fields``: default ``out/fields``."""
    scenes = read_dataset_root(root)
    out = Path(out)
    fields = Path(fields) if fields is not None else out / "fields"
    executor = executor or InProcessExecutor()
    field_fps, eval_fps, reused, failed, tasks = {}, {}, {}, {}, {}
    for s in scenes:
        fdir = fields / s.name
        try:
            fp = field_fps[s.name] = field_fingerprint(s.path, field_spec)
            efp = eval_fps[s.name] = _eval_fingerprint(s, fp, spec)
        except (RealmError, OSError) as e:  # e.g. no 3DGS PLY: this scene fails, the others go on
            failed[s.name] = one_line_error(e)
            continue
        current = field_is_current(fdir, fp)
        saved = load_result(out / EVAL_DIR / s.name / "eval.json", efp) if current else None
        if saved is not None:
            reused[s.name] = eval_summary(saved)
            continue
        kw = {
            "field_dir": str(fdir) if current else None,
            "field_spec": field_spec,
            "spec": spec,
            "backend": backend,
        }
        tasks[s.name] = Task(s.name, eval_task, (str(s.path),), kw, device=device)

    def finish(scene: DatasetScene, outcome: TaskOutcome) -> dict[str, Any]:
        r = outcome.result
        if r["field"] is not None:
            write_field(fields / scene.name, r["field"]["files"], field_fps[scene.name])
        d = {**r["eval"], "fingerprint": eval_fps[scene.name], "wall_s": outcome.wall_s}
        write_bytes_atomic(out / EVAL_DIR / scene.name / "eval.md", r["markdown"].encode())
        write_json_atomic(out / EVAL_DIR / scene.name / "eval.json", finite(d))
        return eval_summary(d)

    statuses = _drive(scenes, tasks, executor, finish, reused, failed, log, progress)
    run = DatasetRun(
        statuses, executor.name, dataset_means([s.summary for s in statuses if s.status != "failed"])
    )
    write_json_atomic(out / "dataset.json", finite(run.to_dict()))
    write_bytes_atomic(
        out / "dataset.md", dataset_markdown(run, title=f"realm eval: {Path(root).name}").encode()
    )
    return run
