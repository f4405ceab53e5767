"""``realm bench accuracy``: the agent's mIoU / mBIoU on seeded synthetic scenes of varied difficulty,
with the SIMULATED 2D models (evaluation tools reading ground truth, docs/SIMULATED_MODELS.md) at
several MLLM error rates, the single-view baseline, and the paper's ablations.

Layout of the output folder::

    OUT/scenes/<name>/     the synthetic scene (reused when its synth.json has the same config)
    OUT/fields/<name>/     its identity field from simulated masks (reused when bench_field.json matches)
    OUT/results.json       every number (per run, scene, object and query) + config + environment
    OUT/report.md          the tables and plots at a glance
    OUT/accuracy_vs_error.png, OUT/stage_times.png
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import re
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._runs import TaskBar, load_result, save_result
from realm._util import file_sha256, resolve_device, write_json_atomic
from realm.bench._config import SCENES, AccuracyConfig, Plan, RunSpec, plan, split_track
from realm.errors import ConfigError, RealmError
from realm.exec import Executor, InProcessExecutor, Task

SIMULATED_NOTE = (
    "All 2D models are SIMULATED (realm.sim): evaluation tools that read the synthetic scenes' ground "
    "truth and err at a documented rate (error model: docs/SIMULATED_MODELS.md). The numbers say how "
    "realm's 3D pipeline copes with 2D models of a known error profile; they say nothing about any real "
    "MLLM or SAM."
)
"""Said at the top of every output of the benchmark."""
FIELD_MARKER = "bench_field.json"
"""File in a field folder recording what it was built from (scene hash, masks, training config)."""


# ----------------------------------------------------------------------------------------- results
@dataclass
class SceneInfo:
    """One prepared benchmark scene."""

    name: str
    description: str
    synth_config: dict[str, Any]
    """``dataclasses.asdict`` of the scene's SynthConfig."""
    scene_dir: str
    field_dir: str
    reused_scene: bool
    reused_field: bool
    num_gaussians: int
    num_train_views: int
    num_test_views: int
    num_objects: int
    width: int
    height: int
    synth_s: float
    """Seconds spent generating and rendering the scene (0 when reused)."""
    field_s: float
    """Seconds spent building the identity field (0 when reused)."""
    field_quality: dict[str, Any] | None
    """Held-out figures of the field (best-match IoU, label purity) from its provenance."""
    unscored_objects: list[str] = field(default_factory=list)
    """Objects of prompts.json without any test-view mask (not visible in a test view): not queried."""
    objects_without_field_id: list[str] = field(default_factory=list)
    """Objects that no identity-field id mostly covers (e.g. too small for the simulated masks): the
    agent cannot choose them, whatever the 2D models answer."""


@dataclass
class SceneRun:
    """One run (error rate + configuration) on one scene."""

    miou: float
    mbiou: float
    coarse_miou: float
    coarse_mbiou: float
    n_queries: int
    found_rate: float
    """Share of queries the agent answered (any object)."""
    right_object_rate: float
    """Share of queries whose chosen field id is mostly (by Gaussians) the queried GT object."""
    correct_rate: float
    """Share of queries with mean test-view IoU >= AccuracyConfig.correct_iou."""
    objects: list[dict[str, Any]]
    queries: list[dict[str, Any]]
    timing_means_s: dict[str, float]
    wall_s: float


@dataclass
class RunResult:
    """One run over every scene; overall numbers are means over scenes (each scene weighs the same)."""

    key: str
    p: float
    overrides: dict[str, Any]
    scenes: dict[str, SceneRun]
    miou: float
    mbiou: float
    coarse_miou: float
    coarse_mbiou: float
    found_rate: float
    right_object_rate: float
    correct_rate: float
    timing_means_s: dict[str, float]
    """Mean seconds per query over every query of every scene."""
    wall_s: float


@dataclass
class AccuracyResult:
    config: AccuracyConfig
    plan: Plan
    scenes: dict[str, SceneInfo]
    runs: dict[str, RunResult]
    environment: dict[str, Any]
    timings_s: dict[str, float]
    """'scenes' (preparing scenes + fields), 'queries' (every run), 'total'; 'scenes' and 'queries' are
    summed over the scene tasks, and with an executor other than in-process 'workers' is their wall time."""
    reused_runs: list[str] = field(default_factory=list)
    """'scene:run key' of the scene runs loaded from OUT/runs/ (their times are from the earlier call)."""
    executor: str = "in-process"
    """Where the scene tasks ran (``Executor.name``)."""

    def to_json(self) -> dict[str, Any]:
        return {
            "simulated_models": True,
            "note": SIMULATED_NOTE,
            "error_model": "docs/SIMULATED_MODELS.md",
            "config": asdict(self.config),
            "environment": self.environment,
            "timings_s": self.timings_s,
            "reused_runs": self.reused_runs,
            "executor": self.executor,
            "scenes": {k: asdict(v) for k, v in self.scenes.items()},
            "main_table": [asdict(r) for r in self.plan.main],
            "ablation_table": [asdict(r) for r in self.plan.ablations],
            "route_table": [asdict(r) for r in self.plan.routes],
            "runs": {k: asdict(v) for k, v in self.runs.items()},
        }


# ------------------------------------------------------------------------------------- environment
def environment_info(device: torch.device, backend: str) -> dict[str, Any]:
    """Machine, device and library versions for the report."""
    from importlib import metadata

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        version = metadata.version("realm-gs")
    except metadata.PackageNotFoundError:  # imported from a source tree (PYTHONPATH), not installed
        import realm

        version = realm.__version__
    # REALM_GIT_COMMIT names the commit of a copy that has no .git (e.g. a checkout copied to a GPU box)
    commit = os.environ.get("REALM_GIT_COMMIT") or None
    try:
        commit = commit or (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                cwd=Path(__file__).resolve().parent,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        pass
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "realm": version,
        "git_commit": commit,
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": str(device),
        "render_backend": backend,
        "cuda": torch.version.cuda if torch.cuda.is_available() else None,
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


# ----------------------------------------------------------------------------------------- scenes
def synth_config(name: str, cfg: AccuracyConfig):
    """The SynthConfig of benchmark scene ``name`` (of either track: ``SCENE@trained`` is SCENE's)."""
    from realm.sim import SynthConfig

    spec = SCENES[split_track(name)[0]]
    views = {"num_train_views": cfg.train_views, "num_test_views": cfg.test_views}
    return SynthConfig.preset(
        cfg.preset,
        seed=cfg.seed + spec.seed_offset,
        **spec.overrides(),
        **{k: v for k, v in views.items() if v > 0},
    )


def _trained_scene(
    surfel_dir: Path, scene_dir: Path, cfg: AccuracyConfig, reuse: bool, *, device: str, log
) -> bool:
    """Write (or reuse, when the surfel scene was reused and the training config is the same) the
    trained-track scene ``scene_dir`` of ``surfel_dir``; True when reused."""
    from realm.sim import trained_track_config, write_trained_track

    tcfg = trained_track_config(
        cfg.trained_steps, data_factor=cfg.trained_data_factor, seed=cfg.seed, cap_max=cfg.trained_cap
    )
    want = _jsonable(tcfg.to_json())
    try:
        have = json.loads((scene_dir / "cfg.json").read_text()).get("config")
    except (OSError, json.JSONDecodeError):
        have = None
    if reuse and have == want and (scene_dir / "gt_source" / "point_cloud.ply").is_file():
        log(f"scene {scene_dir.name}: reusing {scene_dir} (same surfel scene and 3DGS training config)")
        return True
    t0 = time.perf_counter()
    rep = write_trained_track(surfel_dir, scene_dir, tcfg, device=device, overwrite=True)
    log(
        f"scene {scene_dir.name}: 3DGS trained ({cfg.trained_steps} steps, {rep['num_gaussians']} Gaussians, "
        f"held-out PSNR {rep['psnr']:.2f} dB) in {time.perf_counter() - t0:.0f} s"
    )
    return False


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _scene_matches(scene_dir: Path, synth_cfg) -> bool:
    marker = scene_dir / "synth.json"
    needed = ("point_cloud.ply", "prompts.json", "instances.json", "split.json", "gaussian_ids.npy")
    if not marker.is_file() or not all((scene_dir / n).exists() for n in needed):
        return False
    try:
        have = json.loads(marker.read_text()).get("config")
    except (OSError, json.JSONDecodeError):
        return False
    return have == _jsonable(asdict(synth_cfg)) and (scene_dir / "test_mask").is_dir()


def _scene_ply(scene_dir: Path) -> Path:
    """The Gaussians' PLY of a benchmark scene: ``point_cloud.ply`` (surfel track) or the last
    ``point_cloud/iteration_<N>/point_cloud.ply`` (trained track, realm train's layout)."""
    iters = sorted(
        (scene_dir / "point_cloud").glob("iteration_*/point_cloud.ply"),
        key=lambda p: int(p.parent.name.split("_")[-1]),
    )
    return iters[-1] if iters else scene_dir / "point_cloud.ply"


def _field_record(scene_dir: Path, cfg: AccuracyConfig) -> dict[str, Any]:
    return _jsonable(
        {
            "scene_sha256": file_sha256(_scene_ply(scene_dir)),
            "masks": _mask_spec(cfg),
            "lift": asdict(_lift_config(cfg)),
        }
    )


def _mask_spec(cfg: AccuracyConfig) -> str:
    return f"sim:seed={cfg.seed}" + (f",{cfg.mask_options}" if cfg.mask_options else "")


def _lift_config(cfg: AccuracyConfig):
    from realm.field import LiftConfig

    return LiftConfig(max_side=cfg.field_max_side)


def _field_matches(field_dir: Path, record: dict[str, Any]) -> bool:
    marker = field_dir / FIELD_MARKER
    if (
        not marker.is_file()
        or not (field_dir / "field.json").is_file()
        or not (field_dir / "tensors.pt").is_file()
    ):
        return False
    try:
        return json.loads(marker.read_text()) == record
    except (OSError, json.JSONDecodeError):
        return False


def prepare_scene(
    name: str,
    cfg: AccuracyConfig,
    out: Path,
    *,
    device: str = "auto",
    backend: str = "auto",
    log=print,
    on_step=lambda label: None,
) -> SceneInfo:
    """Write benchmark scene ``name`` under ``out/scenes`` and build its identity field from SIMULATED
    masks under ``out/fields``; either is reused when already there with the same configuration."""
    from realm.field._build import build_field
    from realm.sim import generate_scene, write_scene

    scfg = synth_config(name, cfg)
    base, track = split_track(name)
    surfel_dir, field_dir = out / "scenes" / base, out / "fields" / name
    scene_dir = out / "scenes" / name
    on_step(f"scene {name}: generating + rendering")
    t0 = time.perf_counter()
    reused_scene = _scene_matches(surfel_dir, scfg)
    if reused_scene:
        log(f"scene {base}: reusing {surfel_dir} (same synth.json config)")
    else:
        write_scene(
            generate_scene(scfg),
            surfel_dir,
            device=device,
            render_backend=backend,
            overwrite=True,
            progress=False,
        )
        log(f"scene {base}: written to {surfel_dir} in {time.perf_counter() - t0:.0f} s")
    if track == "trained":
        reused_scene = _trained_scene(surfel_dir, scene_dir, cfg, reused_scene, device=device, log=log)
    synth_s = 0.0 if reused_scene else time.perf_counter() - t0

    on_step(f"field {name}: SIMULATED masks lifted by blend weight")
    t0 = time.perf_counter()
    record = _field_record(scene_dir, cfg)
    reused_field = _field_matches(field_dir, record)
    if reused_field:
        log(f"field {name}: reusing {field_dir} (same scene, masks and lifting config)")
    else:
        if field_dir.exists():
            shutil.rmtree(field_dir)
        build_field(
            scene_dir,
            _mask_spec(cfg),
            field_dir,
            lift=_lift_config(cfg),
            device=device,
            backend=backend,
            progress=False,
            log=lambda s: log(f"field {name}: {s}"),
        )
        write_json_atomic(field_dir / FIELD_MARKER, record)
        log(f"field {name}: built in {time.perf_counter() - t0:.0f} s")
    field_s = 0.0 if reused_field else time.perf_counter() - t0

    meta = json.loads((field_dir / "field.json").read_text())
    split = json.loads((scene_dir / "split.json").read_text())
    instances = json.loads((scene_dir / "instances.json").read_text())
    return SceneInfo(
        name=name,
        description=SCENES[split_track(name)[0]].description
        + (f" (3DGS trained, {cfg.trained_steps} steps)" if split_track(name)[1] == "trained" else ""),
        synth_config=_jsonable(asdict(scfg)),
        scene_dir=str(scene_dir),
        field_dir=str(field_dir),
        reused_scene=reused_scene,
        reused_field=reused_field,
        num_gaussians=int(meta["num_gaussians"]),
        num_train_views=len(split["train"]),
        num_test_views=len(split["test"]),
        num_objects=sum(1 for i in instances if i["kind"] == "object"),
        width=scfg.width,
        height=scfg.height,
        synth_s=round(synth_s, 3),
        field_s=round(field_s, 3),
        field_quality=meta.get("provenance", {}).get("quality"),
    )


def load_dataset(info: SceneInfo, cfg: AccuracyConfig, out: Path):
    """The scene as a LERF-Mask dataset with the configured query subset. Objects of prompts.json that
    no test view shows get no ground truth; they are left out (listed in ``info.unscored_objects``)."""
    from realm.eval import read_dataset

    root = Path(info.scene_dir)
    prompts = json.loads((root / "prompts.json").read_text())
    masked = {p.stem for d in (root / "test_mask").iterdir() if d.is_dir() for p in d.glob("*.png")}
    info.unscored_objects = sorted(set(prompts) - masked)
    prompt_file = None
    if info.unscored_objects:
        prompt_file = out / "prompts" / f"{info.name}.json"
        write_json_atomic(prompt_file, {k: v for k, v in prompts.items() if k in masked})
    ds = read_dataset(root, prompts=prompt_file)
    if cfg.queries_per_kind > 0:
        n = cfg.queries_per_kind
        sub = {
            o: [q for kind in ("explicit", "implicit") for q in [q for q in qs if q.kind == kind][:n]]
            for o, qs in ds.prompts.items()
        }
        ds = dataclasses.replace(ds, prompts=sub)
    return ds


def count_queries(ds, kinds: tuple[str, ...]) -> int:
    return sum(1 for _, q in ds.queries() if q.kind in kinds)


# ------------------------------------------------------------------------------------------- runs
class CachedOracle:
    """A ground-truth oracle (``realm.agent.GroundTruthOracle``) that keeps the id maps it rendered, per
    camera (pose, intrinsics and size), so that every query and run of a scene renders the ground truth
    of its candidate views once. The maps are the same; only evaluation overhead ('oracle_gt') is saved.
    At most ``max_views`` maps are kept (least recently used dropped first)."""

    def __init__(self, oracle, *, max_views: int = 1024):
        self.inner = oracle
        self.max_views = max_views
        self._maps: dict[bytes, np.ndarray] = {}
        self.hits = 0
        self.misses = 0

    def __getattr__(self, name: str):  # gaussian_ids, scene, ... of the wrapped oracle
        return getattr(self.inner, name)

    @staticmethod
    def camera_key(cameras, i: int) -> bytes:
        parts = [cameras.world_to_cam[i]] + [
            np.asarray(getattr(cameras, a)[i], np.float64)
            for a in ("fx", "fy", "cx", "cy", "width", "height")
        ]
        return b"".join(np.ascontiguousarray(p, np.float64).tobytes() for p in parts)

    def id_maps(self, cameras) -> np.ndarray:
        """(C, H, W) int32 ground-truth id maps, as the wrapped oracle's."""
        keys = [self.camera_key(cameras, i) for i in range(len(cameras))]
        miss = [i for i, k in enumerate(keys) if k not in self._maps]
        self.hits += len(keys) - len(miss)
        self.misses += len(miss)
        if miss:
            fresh = self.inner.id_maps(cameras[miss])
            for i, m in zip(miss, fresh, strict=True):
                self._maps[keys[i]] = m.astype(np.uint16 if m.max(initial=0) < 2**16 else np.int32)
        out = []
        for k in keys:
            m = self._maps.pop(k)
            self._maps[k] = m  # most recently used last
            out.append(m.astype(np.int32))
        while len(self._maps) > self.max_views:
            self._maps.pop(next(iter(self._maps)))
        return np.stack(out)


def _nanmean(xs: list[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return float(np.mean(xs)) if xs else float("nan")


def field_to_gt(field_dir: str | Path, scene_dir: str | Path) -> dict[int, int]:
    """Identity-field id -> the GT instance id most of its Gaussians carry (the synthetic scene's
    ground truth; used only to score whether a query chose the right object)."""
    from realm.field import IdentityField

    with torch.no_grad():
        labels = IdentityField.load(field_dir).gaussian_labels().cpu().numpy()
    gt = np.load(Path(scene_dir) / "gaussian_ids.npy").astype(np.int64)
    assert labels.shape == gt.shape, (labels.shape, gt.shape)
    out = {}
    for k in np.unique(labels):
        counts = np.bincount(gt[labels == k])
        out[int(k)] = int(counts.argmax())
    return out


RUNS_DIR = "runs"
"""Folder (in OUT) of the saved per-scene run results that a later call reuses."""


def run_fingerprint(cfg: AccuracyConfig, spec: RunSpec, info: SceneInfo, field_record: dict, commit) -> dict:
    """Everything a scene's run result depends on: scene, field, error model, query config, query set,
    and the realm commit (uncommitted code changes are not seen: delete OUT/runs/ to recompute)."""
    from realm.sim import SimGrounderConfig, SimSegmenterConfig

    return _jsonable(
        {
            "synth": info.synth_config,
            "field": field_record,
            "p": spec.p,
            "seed": cfg.seed,
            "grounder": asdict(SimGrounderConfig()),
            "segmenter": asdict(SimSegmenterConfig()),
            "query": asdict(spec.query_config(cfg.query)),
            **_route_fingerprint(spec),
            "kinds": list(cfg.kinds),
            "queries_per_kind": cfg.queries_per_kind,
            "correct_iou": cfg.correct_iou,
            "git_commit": commit,
        }
    )


def _route_fingerprint(spec: RunSpec) -> dict[str, Any]:
    """A routed run's route and concept-segmenter error model (nothing for an MLLM-only run, whose
    fingerprint is then what it was before routes existed)."""
    if spec.route == "mllm":
        return {}
    from realm.sim import SimConceptConfig

    return {"route": spec.route, "concept_segmenter": asdict(SimConceptConfig())}


def _run_path(out: Path, scene: str, key: str) -> Path:
    return out / RUNS_DIR / scene / (re.sub(r"[^A-Za-z0-9._-]", "_", key) + ".json")


def load_saved_run(path: Path, fingerprint: dict) -> SceneRun | None:
    """The saved result at ``path`` when its fingerprint equals ``fingerprint``, else None."""
    d = load_result(path, fingerprint)
    try:
        return SceneRun(**d["result"]) if d is not None else None
    except (TypeError, KeyError):
        return None


def score_run(
    ev, *, wall_s: float, f2gt: dict[int, int], name_to_gt: dict[str, int], correct_iou: float
) -> SceneRun:
    """Summarise one scene's EvalRun (+ whether each query chose the right object)."""
    queries = []
    for q in ev.queries:
        d = dict(q.__dict__)
        answer = f2gt.get(q.target_id) if q.target_id is not None else None
        d["answer_gt_id"] = answer
        d["right_object"] = bool(q.found and answer is not None and answer == name_to_gt.get(q.object))
        d["object_in_field"] = name_to_gt.get(q.object) in set(f2gt.values())
        queries.append(d)
    n = len(queries)
    return SceneRun(
        miou=ev.table.miou,
        mbiou=ev.table.mbiou,
        coarse_miou=ev.coarse_table.miou,
        coarse_mbiou=ev.coarse_table.mbiou,
        n_queries=n,
        found_rate=sum(q["found"] for q in queries) / max(n, 1),
        right_object_rate=sum(q["right_object"] for q in queries) / max(n, 1),
        correct_rate=sum(bool(q["miou"] >= correct_iou) for q in queries) / max(n, 1),
        objects=[asdict(o) for o in ev.table.objects],
        queries=queries,
        timing_means_s=ev.timing_means(),
        wall_s=round(wall_s, 3),
    )


def combine(spec: RunSpec, per_scene: dict[str, SceneRun]) -> RunResult:
    """Overall numbers of a run: the mean over scenes; timings: the mean over all queries."""
    qs = [q for s in per_scene.values() for q in s.queries]
    keys = sorted({k for q in qs for k in q["timings"]})
    return RunResult(
        key=spec.key,
        p=spec.p,
        overrides=dict(spec.overrides),
        scenes=per_scene,
        miou=_nanmean([s.miou for s in per_scene.values()]),
        mbiou=_nanmean([s.mbiou for s in per_scene.values()]),
        coarse_miou=_nanmean([s.coarse_miou for s in per_scene.values()]),
        coarse_mbiou=_nanmean([s.coarse_mbiou for s in per_scene.values()]),
        found_rate=_nanmean([s.found_rate for s in per_scene.values()]),
        right_object_rate=_nanmean([s.right_object_rate for s in per_scene.values()]),
        correct_rate=_nanmean([s.correct_rate for s in per_scene.values()]),
        timing_means_s={k: float(np.mean([q["timings"].get(k, 0.0) for q in qs])) for k in keys},
        wall_s=round(sum(s.wall_s for s in per_scene.values()), 3),
    )


@dataclass
class _Tally:
    """What running the scenes fills in, in this process or collected from worker processes."""

    scenes: dict[str, SceneInfo]
    per_run: dict[str, dict[str, SceneRun]]
    """Run key -> scene -> that scene's result."""
    reused: list[str] = field(default_factory=list)
    """'scene:run key' of the runs loaded from OUT/runs/."""
    timings: dict[str, float] = field(default_factory=dict)


def _run_scene(
    cfg: AccuracyConfig,
    name: str,
    out: Path,
    the_plan: Plan,
    env: dict[str, Any],
    bar: TaskBar,
    progress: tuple[int, int],
    *,
    device: str,
    backend: str,
) -> _Tally:
    """Prepare scene ``name`` of ``cfg`` and run (or reuse from OUT/runs/) each of its runs in this
    process; ``progress``: the bar's (scenes, queries) tasks. Returns the scene's share of the suite
    (timings 'scenes' and 'queries')."""
    from realm.agent import Agent
    from realm.eval._runner import evaluate
    from realm.models import build_grounder, build_segmenter
    from realm.scene import load_scene
    from realm.sim import ground_truth_oracle, read_ground_truth

    tally = _Tally({}, {r.key: {} for r in the_plan.runs})
    scenes, per_run, reused, timings = tally.scenes, tally.per_run, tally.reused, tally.timings
    t_scenes, t_q = progress
    t0 = time.perf_counter()
    scenes[name] = prepare_scene(
        name,
        cfg,
        out,
        device=device,
        backend=backend,
        log=bar.log,
        on_step=lambda label: bar.update(t_scenes, description=label),
    )
    bar.update(t_scenes, advance=2)
    timings["scenes"] = time.perf_counter() - t0

    info = scenes[name]
    ds = load_dataset(info, cfg, out)
    bar.grow(t_q, len(the_plan.runs) * count_queries(ds, cfg.kinds))
    t0 = time.perf_counter()
    instances = json.loads((Path(info.scene_dir) / "instances.json").read_text())
    name_to_gt = {i["name"]: int(i["id"]) for i in instances}
    f2gt = field_to_gt(info.field_dir, info.scene_dir)
    covered = set(f2gt.values())
    info.objects_without_field_id = sorted(
        i["name"] for i in instances if i["kind"] == "object" and i["id"] not in covered
    )
    record = _field_record(Path(info.scene_dir), cfg)
    agent = None
    grounders: dict[float, Any] = {}
    for r_i, spec in enumerate(the_plan.runs):
        tag = f"[{name} {r_i + 1}/{len(the_plan.runs)}] {spec.key}"
        fp = run_fingerprint(cfg, spec, info, record, env.get("git_commit"))
        path = _run_path(out, name, spec.key)
        res = load_saved_run(path, fp) if cfg.reuse_runs else None
        if res is not None:
            per_run[spec.key][name] = res
            reused.append(f"{name}:{spec.key}")
            bar.update(t_q, advance=res.n_queries)
            bar.log(f"{tag}: reusing {path} (same fingerprint)")
            continue
        if agent is None:
            loaded = load_scene(info.scene_dir)
            truth = read_ground_truth(Path(info.scene_dir))
            if loaded.gaussians is None:  # pragma: no cover - realm.sim scenes have their PLY
                raise ConfigError(f"{info.scene_dir}: no 3DGS PLY")
            oracle = ground_truth_oracle(
                info.scene_dir,
                loaded.gaussians.to(resolve_device(device)),
                truth.gaussian_ids,
                backend=backend,
            )
            agent = Agent(
                loaded,
                info.field_dir,
                grounder=f"sim:p={spec.p},seed={cfg.seed}",
                segmenter=f"sim:seed={cfg.seed}",
                cfg=cfg.query,
                ground_truth=CachedOracle(oracle, max_views=cfg.oracle_cache_views),
                device=device,
                backend=backend,
            )
        if spec.p not in grounders:
            grounders[spec.p] = build_grounder(f"sim:p={spec.p},seed={cfg.seed}", ground_truth=truth)
        # one engine per scene: candidate views (K-means, renders, id maps) are cached per
        # view-choice configuration and shared by every run and error rate
        run_agent = agent.with_models(grounder=grounders[spec.p])
        if spec.route != "mllm":  # the router: noun phrases to the SIMULATED concept segmenter
            concept = build_segmenter(f"sim-concept:seed={cfg.seed}", ground_truth=truth)
            run_agent = run_agent.with_models(segmenter=concept)
        base = bar.completed(t_q)

        def on_query(k: int, n: int, text: str, base=base, spec=spec) -> None:
            bar.update(t_q, completed=base + k, description=f"{name} | {spec.key} | {text[:40]}")

        ts = time.perf_counter()
        ev = evaluate(run_agent, ds, kinds=cfg.kinds, on_query=on_query, cfg=spec.query_config(cfg.query))
        res = score_run(
            ev,
            wall_s=time.perf_counter() - ts,
            f2gt=f2gt,
            name_to_gt=name_to_gt,
            correct_iou=cfg.correct_iou,
        )
        save_result(path, fp, {"result": asdict(res)})
        per_run[spec.key][name] = res
        bar.update(t_q, completed=base + res.n_queries)
        bar.log(
            f"{tag}: mIoU {100 * res.miou:.1f} mBIoU {100 * res.mbiou:.1f} (coarse "
            f"{100 * res.coarse_miou:.1f}), right object {100 * res.right_object_rate:.0f}% of "
            f"{res.n_queries} queries, {res.wall_s:.1f} s"
        )
    timings["queries"] = time.perf_counter() - t0
    return tally


def scene_task(
    cfg: AccuracyConfig, name: str, out: str, env: dict[str, Any], *, backend: str, device: str
) -> _Tally:
    """Scene ``name``'s share of the suite as an executor task on a worker (e.g. a Ray task): no
    progress bar; its scene, field and runs are cached under OUT, which the worker must see."""
    bar = TaskBar(False, None)
    return _run_scene(cfg, name, Path(out), plan(cfg), env, bar, (0, 0), device=device, backend=backend)


def _run_scenes(
    cfg: AccuracyConfig,
    out: Path,
    the_plan: Plan,
    env: dict[str, Any],
    bar: TaskBar,
    executor: Executor,
    *,
    device: str,
    backend: str,
) -> _Tally:
    """Every scene of ``cfg`` as one task of ``executor``; their shares of the suite merged in the
    configured order ('scenes' and 'queries' times summed over the tasks; with an executor other than
    in-process, 'workers' is the wall time of the tasks). A failed scene does not stop the others; it
    raises (after them) a RealmError naming it, and a rerun resumes from the runs saved in OUT/runs/."""
    progress = (bar.add("scenes", 2 * len(cfg.suite_scenes())), bar.add("queries", 0))
    here = isinstance(executor, InProcessExecutor)
    tasks = [
        Task(
            name,
            partial(_run_scene, cfg, name, out, the_plan, env, bar, progress),
            kwargs={"backend": backend},
            device=device,
        )
        if here
        else Task(name, scene_task, (cfg, name, str(out), env), kwargs={"backend": backend}, device=device)
        for name in cfg.suite_scenes()
    ]
    if not here:
        bar.log(f"running {len(tasks)} scenes as tasks of {executor.name}")
    t0 = time.perf_counter()
    shares: dict[str, _Tally] = {}
    failed: dict[str, str] = {}
    for outcome in executor.map(tasks):
        if outcome.ok:
            shares[outcome.key] = outcome.result
            if not here:
                bar.update(progress[0], advance=2)
                bar.log(f"scene {outcome.key}: done ({outcome.wall_s:.0f} s)")
        else:
            failed[outcome.key] = outcome.error
            bar.log(f"scene {outcome.key}: FAILED: {outcome.error}")
    bar.update(progress[0], description="scenes done")
    if failed:
        lines = "; ".join(f"{k}: {v}" for k, v in failed.items())
        raise RealmError(
            f"{len(failed)} of {len(tasks)} scenes failed ({lines}); the other scenes' runs are saved in "
            f"{out / RUNS_DIR}, a rerun resumes"
        )
    tally = _Tally({}, {r.key: {} for r in the_plan.runs})
    for name in cfg.suite_scenes():  # in the configured order, whatever order the tasks finished in
        share = shares[name]
        tally.scenes[name] = share.scenes[name]
        for key, runs in share.per_run.items():
            tally.per_run[key][name] = runs[name]
        tally.reused.extend(share.reused)
        for k in ("scenes", "queries"):
            tally.timings[k] = tally.timings.get(k, 0.0) + share.timings.get(k, 0.0)
    if not here:
        tally.timings["workers"] = time.perf_counter() - t0
    return tally


def run_accuracy(
    cfg: AccuracyConfig,
    out: str | Path,
    *,
    device: str = "auto",
    backend: str = "auto",
    progress: bool = True,
    console=None,
    write: bool = True,
    executor: Executor | None = None,
) -> AccuracyResult:
    """Run the accuracy suite of ``cfg`` into ``out`` and (with ``write``) write results.json,
    report.md and the plots there. ``console``: a rich Console for progress and log lines (None: a new
    one when ``progress``, else silent). ``executor``: where the scenes run, one task each (default:
    in this process; ``realm.exec.RayExecutor`` for Ray); the numbers do not depend on it."""
    if console is None and progress:
        from rich.console import Console

        console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(device)
    t_all = time.perf_counter()
    the_plan = plan(cfg)
    env = environment_info(dev, backend)
    executor = executor or InProcessExecutor()
    with TaskBar(progress, console) as bar:
        bar.log(f"realm bench accuracy -> {out}")
        bar.log(SIMULATED_NOTE)
        tally = _run_scenes(cfg, out, the_plan, env, bar, executor, device=device, backend=backend)
    timings = tally.timings
    timings["total"] = time.perf_counter() - t_all
    runs = {spec.key: combine(spec, tally.per_run[spec.key]) for spec in the_plan.runs}
    result = AccuracyResult(
        cfg,
        the_plan,
        tally.scenes,
        runs,
        env,
        {k: round(v, 3) for k, v in timings.items()},
        tally.reused,
        executor.name,
    )
    if write:
        from realm.bench._report import write_report

        write_report(result, out)
        if console is not None:
            console.print(f"wrote {out / 'report.md'} and {out / 'results.json'} ({timings['total']:.0f} s)")
    return result
