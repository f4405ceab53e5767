"""Configuration of ``realm bench accuracy``: the scenes, error rates, ablations and every size."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from realm.agent import QueryConfig
from realm.errors import ConfigError


@dataclass(frozen=True)
class SceneSpec:
    """One benchmark scene: the difficulty knobs applied on top of a ``realm.sim`` preset."""

    description: str
    """What makes this scene easy or hard (shown in the report)."""
    num_objects: int
    """Queryable objects (SynthConfig.num_objects)."""
    cluster_probability: float
    """Chance that an object is placed right next to another, so that they occlude each other."""
    min_small_objects: int
    """Objects only a few centimetres across (die, battery)."""
    num_lookalike_pairs: int
    """Pairs of same-category objects that differ only in colour (distractors)."""
    seed_offset: int
    """The scene's seed is ``AccuracyConfig.seed + seed_offset`` (so scenes differ in layout too)."""

    def overrides(self) -> dict[str, Any]:
        """The SynthConfig fields this spec sets (the rest come from the preset)."""
        return {
            "num_objects": self.num_objects,
            "cluster_probability": self.cluster_probability,
            "min_small_objects": self.min_small_objects,
            "num_lookalike_pairs": self.num_lookalike_pairs,
        }


SCENES: dict[str, SceneSpec] = {
    "standard": SceneSpec("the preset's defaults with 8 objects (the quick suite's scene)", 8, 0.6, 1, 2, 0),
    "easy": SceneSpec(
        "few objects, spread out; no look-alike pairs, no small object required", 6, 0.0, 0, 0, 1
    ),
    "cluttered": SceneSpec(
        "many objects, every one placed against another (heavy occlusion)", 12, 1.0, 1, 2, 2
    ),
    "lookalikes": SceneSpec("four same-category pairs that differ only in colour", 10, 0.6, 1, 4, 3),
    "small-objects": SceneSpec("both small categories (die, battery) among look-alikes", 10, 0.6, 2, 1, 4),
}
"""Named benchmark scenes (``AccuracyConfig.scenes`` picks among them)."""
TRACK_SEP = "@"
"""A scene task of the trained track is named ``SCENE@trained``."""


def split_track(name: str) -> tuple[str, str]:
    """('easy', 'trained') for the scene task 'easy@trained', ('easy', 'surfel') for 'easy'."""
    base, _, track = name.partition(TRACK_SEP)
    return base, track or "surfel"


ABLATIONS: dict[str, dict[str, Any]] = {
    "no-global": {"use_global": False},
    "no-local": {"use_local": False},
    "random-views": {"view_sampling": "random"},
    "kmeans-no-topk": {"topk_ids": False},
    "no-verify": {"verify_margin": 0},
    "no-band": {"refine_ignore_px": 0},
    "no-fallback": {"fallback_views": 0},
    "refine-all": {"refine_confidence": 1.0, "refine_ignore_px": 0},
}
"""Named single-switch ablations of the full method (the paper's Table 4), as QueryConfig overrides."""

ABLATION_TITLES: dict[str, str] = {
    "no-global": "w/o global stage (one random view)",
    "no-local": "w/o local stage (coarse mask)",
    "random-views": "random views instead of K-means",
    "kmeans-no-topk": "K-means w/o top-K ids",
    "no-verify": "w/o verification of close votes (realm addition)",
    "no-band": "L1 on every pixel, no band around the masks (realm addition)",
    "no-fallback": "no fallback views when no global view grounds (realm addition)",
    "refine-all": "the paper's refinement (every visible Gaussian, every pixel)",
}
"""Row titles of the named ablations in the report."""

QUICK_QUERY = QueryConfig(steps=25)
"""The quick suite's query configuration: the paper's, with half its refinement steps (the CPU refinement
dominates the run time; on the quick scene 25 and 50 steps give the same masks)."""

BASELINE_OVERRIDES: dict[str, Any] = {"use_global": False, "use_local": False}
"""The single-view baseline: one view, its LMSeg answer lifted to 3D, no refinement."""


@dataclass(frozen=True)
class AccuracyConfig:
    """Every size of ``realm bench accuracy`` (defaults: the full suite, meant for a GPU).

    All 2D models are realm.sim's SIMULATED models (evaluation tools that read ground truth and err at a
    documented rate, docs/SIMULATED_MODELS.md); the numbers say how the 3D pipeline copes with 2D
    models of a known error profile, nothing about any real model.
    """

    scenes: tuple[str, ...] = ("easy", "cluttered", "lookalikes", "small-objects")
    """Benchmark scenes, by name (see ``realm.bench.SCENES``: standard, easy, cluttered, lookalikes, small-objects)."""
    preset: Literal["small", "default"] = "default"
    """``realm.sim`` preset the scenes start from ('default': 320x240, 120 train views; 'small': 160x120, 48)."""
    train_views: int = 0
    """Training cameras per scene (0: the preset's, 48 for 'small', 120 for 'default')."""
    test_views: int = 0
    """Held-out (scored) cameras per scene (0: the preset's, 6 for 'small', 12 for 'default')."""
    seed: int = 0
    """Seed of the scenes (plus each scene's offset), the simulated masks, grounder and segmenter."""
    mask_options: str = ""
    """Further options of the simulated masks the identity fields are built from (``SimMaskConfig``
    fields, 'key=value,...', e.g. 'min_region_px=8,boundary_px_max=1,split_min_area_px=100': its
    pixel sizes scaled from the default preset's 320x240 to the small preset's 160x120; empty: its
    defaults)."""
    error_rates: tuple[float, ...] = (0.0, 0.1, 0.3, 0.5)
    """Simulated-MLLM error rates p (share of answers naming a wrong visible object) of the main table."""
    baseline: bool = True
    """Also run the single-view baseline (no global vote, no local stage) at every error rate."""
    routed_error_rates: tuple[float, ...] = ()
    """Error rates at which the full method also runs on the routed path: the query router sends
    explicit noun phrases to the SIMULATED concept segmenter (``sim-concept``, no MLLM call) and the
    other queries to the simulated MLLM; the route table shows it beside the MLLM path."""
    ablation_p: float = 0.3
    """Error rate at which the ablations run."""
    ablations: tuple[str, ...] = (
        "no-global",
        "no-local",
        "random-views",
        "kmeans-no-topk",
        "no-verify",
        "no-fallback",
        "no-band",
        "refine-all",
    )
    """Named single-switch ablations (see ``realm.bench.ABLATIONS``)."""
    n_cluster_sweep: tuple[int, ...] = (8, 16)
    """Ablation values of QueryConfig.n_cluster (K-means clusters; empty: no sweep)."""
    n_global_sweep: tuple[int, ...] = (1, 4)
    """Ablation values of QueryConfig.n_global (global views voted over; empty: no sweep)."""
    steps_sweep: tuple[int, ...] = (10, 25)
    """Ablation values of QueryConfig.steps (local refinement steps; empty: no sweep). Adam moves a mask
    logit by about ``refine_lr`` per step from +-``init_logit``, so with the defaults (0.1, 2.0) fewer
    than about 20 steps cannot flip any Gaussian: 10 steps give the coarse mask."""
    kinds: tuple[Literal["explicit", "implicit"], ...] = ("explicit", "implicit")
    """Query kinds run (the scenes' prompts.json holds both)."""
    queries_per_kind: int = 1
    """At most this many queries per object and kind, in prompts.json order (0: all)."""
    field_max_side: int = 320
    """The identity field lifts the masks at a resolution of at most this many pixels on the longer side."""
    correct_iou: float = 0.5
    """Reported alongside mIoU: share of queries whose mean test-view IoU is at least this."""
    reuse_runs: bool = True
    """Reuse a scene's saved run result (OUT/runs/) when its fingerprint (scene, field, error model,
    query config, queries, realm commit) matches, so an interrupted suite resumes where it stopped."""
    oracle_cache_views: int = 1024
    """Ground-truth id maps kept per scene for the simulated models (each view's rendered once; 0: none)."""
    query: QueryConfig = QueryConfig()
    """The full method's configuration; baseline and ablations override single fields of it."""
    track: Literal["surfel", "trained", "both"] = "surfel"
    """Which scenes the suite runs: 'surfel' (the generated surfel scenes), 'trained' (a 3DGS trained by
    ``realm train`` on each scene's rendered train images and cameras, ground truth the surfel scene's:
    ``realm.sim.write_trained_track``), 'both' (side by side; scene tasks named ``SCENE@trained``)."""
    trained_steps: int = 500
    """3DGS training steps of the trained track (``realm.sim.trained_track_config``)."""
    trained_data_factor: int = 1
    """The trained track's 3DGS trains on the train images downscaled by this factor."""
    trained_cap: int = 8_000
    """Most Gaussians the trained track's 3DGS grows to (``TrainConfig.cap_max``)."""

    def suite_scenes(self) -> tuple[str, ...]:
        """The scene tasks of the suite: ``scenes`` (surfel track) and/or ``SCENE@trained`` (trained)."""
        surfel = self.scenes if self.track in ("surfel", "both") else ()
        trained = tuple(f"{s}{TRACK_SEP}trained" for s in self.scenes) if self.track != "surfel" else ()
        return (*surfel, *trained)

    def __post_init__(self) -> None:
        unknown = [s for s in self.scenes if s not in SCENES]
        if unknown or not self.scenes:
            raise ConfigError(f"scenes={self.scenes}: choose among {', '.join(SCENES)}")
        if len(set(self.scenes)) != len(self.scenes):
            raise ConfigError(f"scenes={self.scenes}: a scene is named twice")
        bad = [a for a in self.ablations if a not in ABLATIONS]
        if bad:
            raise ConfigError(f"ablations={self.ablations}: choose among {', '.join(ABLATIONS)}")
        rates = [*self.error_rates, self.ablation_p, *self.routed_error_rates]
        if not self.error_rates or any(not 0.0 <= p <= 1.0 for p in rates):
            raise ConfigError(f"error rates {rates} must be in [0, 1] (and at least one given)")
        if not self.kinds:
            raise ConfigError("kinds is empty: run at least one query kind")
        if self.oracle_cache_views < 0:
            raise ConfigError(f"oracle_cache_views={self.oracle_cache_views} must be >= 0")
        if self.train_views < 0 or self.test_views < 0:
            raise ConfigError(f"train_views={self.train_views}, test_views={self.test_views} must be >= 0")
        if self.queries_per_kind < 0 or self.field_max_side < 8:
            raise ConfigError(
                f"queries_per_kind={self.queries_per_kind} must be >= 0 and field_max_side={self.field_max_side} >= 8"
            )
        if any(v < 1 for v in (*self.n_cluster_sweep, *self.n_global_sweep)) or any(
            v < 0 for v in self.steps_sweep
        ):
            raise ConfigError("sweep values must be >= 1 (n_cluster, n_global) and >= 0 (steps)")

    @staticmethod
    def quick() -> AccuracyConfig:
        """The CI-sized suite (minutes on 2 CPU cores): one small 8-object scene, error rates 0 and
        0.3, three ablations at 0.3, the routed path at 0.3, one explicit query per object, the field lifted at 160 px, and half the
        paper's refinement steps (``QUICK_QUERY``)."""
        return AccuracyConfig(
            scenes=("standard",),
            preset="small",
            error_rates=(0.0, 0.3),
            routed_error_rates=(0.3,),
            ablations=("no-global", "no-local", "random-views"),
            n_cluster_sweep=(),
            n_global_sweep=(),
            steps_sweep=(),
            kinds=("explicit",),
            queries_per_kind=1,
            field_max_side=160,
            query=QUICK_QUERY,
        )

    def with_overrides_of(self, other: AccuracyConfig) -> AccuracyConfig:
        """This config with every field that ``other`` sets away from the defaults taken from ``other``
        (so ``--quick --cfg.seed 3`` is the quick suite with seed 3). QueryConfig fields merge one by one."""
        default = AccuracyConfig()
        changes: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "query":
                continue
            if getattr(other, f.name) != getattr(default, f.name):
                changes[f.name] = getattr(other, f.name)
        q_changes = {
            f.name: getattr(other.query, f.name)
            for f in dataclasses.fields(QueryConfig)
            if getattr(other.query, f.name) != getattr(default.query, f.name)
        }
        changes["query"] = dataclasses.replace(self.query, **q_changes)
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class RunSpec:
    """One evaluation run: an error rate and a query configuration, on every scene."""

    key: str
    """Unique id, e.g. ``p=0.3`` or ``p=0.3,use_local=False``."""
    p: float
    """Simulated-MLLM error rate."""
    overrides: tuple[tuple[str, Any], ...]
    """QueryConfig fields set away from ``AccuracyConfig.query``."""
    route: str = "mllm"
    """"mllm": every query to the simulated MLLM; "auto": the query router, explicit noun phrases to the
    SIMULATED concept segmenter (``AccuracyConfig.routed_error_rates``)."""

    def query_config(self, base: QueryConfig) -> QueryConfig:
        return dataclasses.replace(base, **dict(self.overrides))


@dataclass(frozen=True)
class TableRow:
    """One row of the main or ablation table, pointing at a run."""

    title: str
    """Row title (method, ablation)."""
    run: str
    """``RunSpec.key`` of the run whose numbers the row shows."""
    method: str = ""
    """'full' or 'single-view' in the main table; the ablation's name (or 'full') in the ablation table."""
    p: float = 0.0
    """Error rate of the run."""


@dataclass(frozen=True)
class Plan:
    runs: tuple[RunSpec, ...]
    """Distinct runs (a run that two rows share, e.g. ``n_cluster=24`` = the full method, runs once)."""
    main: tuple[TableRow, ...]
    ablations: tuple[TableRow, ...]
    routes: tuple[TableRow, ...] = ()
    """The route table: at each routed error rate the MLLM path and the routed path."""


def _run(p: float, overrides: dict[str, Any], base: QueryConfig, route: str = "mllm") -> RunSpec:
    eff = {k: v for k, v in overrides.items() if getattr(base, k) != v}
    key = ",".join([f"p={p:g}"] + [f"{k}={v}" for k, v in sorted(eff.items())])
    if route != "mllm":
        key += f",route={route}"
    return RunSpec(key, float(p), tuple(sorted(eff.items())), route)


def plan(cfg: AccuracyConfig) -> Plan:
    """The runs of ``cfg`` and the table rows that show them."""
    base = cfg.query
    runs: dict[str, RunSpec] = {}

    def add(p: float, overrides: dict[str, Any], route: str = "mllm") -> str:
        r = _run(p, overrides, base, route)
        runs.setdefault(r.key, r)
        return r.key

    main: list[TableRow] = []
    for p in cfg.error_rates:
        main.append(TableRow("REALM (full)", add(p, {}), "full", p))
        if cfg.baseline:
            main.append(TableRow("single-view baseline", add(p, BASELINE_OVERRIDES), "single-view", p))
    ab: list[TableRow] = []
    sweeps = bool(cfg.n_cluster_sweep or cfg.n_global_sweep or cfg.steps_sweep)
    if cfg.ablations or sweeps:
        pa = cfg.ablation_p
        ab.append(TableRow("REALM (full)", add(pa, {}), "full", pa))
        for name in cfg.ablations:
            ab.append(TableRow(ABLATION_TITLES[name], add(pa, ABLATIONS[name]), name, pa))
        for field_name, values in (
            ("n_cluster", cfg.n_cluster_sweep),
            ("n_global", cfg.n_global_sweep),
            ("steps", cfg.steps_sweep),
        ):
            for v in values:
                title = f"{field_name} = {v}" + (" (default)" if getattr(base, field_name) == v else "")
                ab.append(TableRow(title, add(pa, {field_name: v}), f"{field_name}={v}", pa))
    routes = []
    for p in cfg.routed_error_rates:
        routes.append(TableRow("MLLM path (REALM full)", add(p, {}), "mllm", p))
        routes.append(TableRow("routed (noun phrases: concept segmenter)", add(p, {}, "auto"), "routed", p))
    return Plan(tuple(runs.values()), tuple(main), tuple(ab), tuple(routes))
