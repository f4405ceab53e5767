"""Procedural tabletop rooms built directly as 3D Gaussians, with ground truth.

:func:`generate_scene` builds a :class:`SynthScene` in memory (Gaussians with per-Gaussian instance
ids, train/test cameras, instance records, prompts); :func:`write_scene` renders every view and writes
the scene folder (see docs/SYNTH.md for the layout). Every random choice comes from the config's seed:
the same config gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm._io import write_png
from realm._util import bounded, check_bounds, resolve_device, rng, umask
from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene
from realm.sim import _layout as lay
from realm.sim._catalog import CATEGORIES, Part, build_parts, draw_spec
from realm.sim._gt import QUERYABLE_KIND, Instance, render_views
from realm.sim._prompts import ObjectFacts, make_prompts, make_set_queries, set_queries_json
from realm.sim._shapes import flat_gaussians
from realm.sim._textures import shade

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SMALL_CATEGORIES = ("die", "battery")
"""Categories of objects only a few centimetres across."""
LIGHT_DIRS = np.array([[0.35, -0.45, 1.0], [-0.6, 0.5, 0.45]])
"""Directions towards the baked key and fill lights (world frame)."""
PROBE_SPACING = 0.006
"""Sample spacing (metres) of the coarse build that measures an object's area."""
FOOTPRINT_CELL = 0.002
"""Footprints keep one sample per cell of this size (metres): collision checks are exact to within it."""
FORMAT_VERSION = 1
"""Version of the scene folder layout written by :func:`write_scene`."""


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a procedural scene (lengths in metres, angles in degrees)."""

    seed: int = 0
    """seed of every random choice"""
    num_objects: int = bounded(10, ge=1)
    """queryable objects on and around the table"""
    width: int = bounded(320, ge=8)
    """image width in pixels"""
    height: int = bounded(240, ge=8)
    """image height in pixels"""
    num_train_views: int = bounded(120, ge=1)
    """training cameras (a handheld walk around the table)"""
    num_test_views: int = bounded(12, ge=1)
    """held-out cameras on the same band"""
    gaussians_per_object: int = bounded(3000, ge=20)
    """Gaussian budget of an object of ``reference_area`` (scaled by sqrt(area / reference_area))"""
    reference_area: float = 0.04
    """surface area (m^2) that gets exactly ``gaussians_per_object``"""
    budget_range: tuple[float, float] = (0.25, 2.0)
    """clamp of an object's budget as a multiple of ``gaussians_per_object``"""
    num_lookalike_pairs: int = 2
    """pairs of same-category objects of different colour (distractors)"""
    num_floor_objects: int = 1
    """objects standing on the floor next to the table instead of on it"""
    min_small_objects: int = 1
    """objects only a few cm across (die, battery)"""
    room_size: float = 4.6
    """side of the square room"""
    wall_height: float = 2.6
    """height of the walls"""
    floor_spacing: float = 0.045
    """Gaussian spacing on the floor"""
    wall_spacing: float = 0.07
    """Gaussian spacing on the walls"""
    furniture_spacing: float = 0.02
    """Gaussian spacing on the table, rug and painting"""
    tangent_scale: float = 0.6
    """tangent standard deviation of an object's surfels as a multiple of the sample spacing"""
    coarse_tangent_scale: float = 0.8
    """the same for the room and furniture (more overlap: no visible gaps between the big surfels)"""
    normal_scale: float = 0.1
    """normal standard deviation of a surfel as a multiple of the sample spacing"""
    min_thickness: float = 0.0003
    """smallest normal standard deviation"""
    opacity: float = bounded(0.98, gt=0.0, lt=1.0)
    """opacity of every Gaussian"""
    sh_degree: int = 1
    """SH degree of the colours (0: view independent; 1: adds a small highlight)"""
    view_dependence: float = 0.08
    """strength of the degree-1 highlight for a fully glossy material (colour units)"""
    ambient: float = 0.5
    """ambient term of the baked lighting"""
    light_strengths: tuple[float, float] = (0.5, 0.18)
    """strengths of the baked key and fill lights"""
    contact_shadow_strength: float = 0.45
    """darkening of supports right next to an object"""
    contact_shadow_radius: float = 0.025
    """reach of the contact shadow"""
    table_shadow_strength: float = 0.4
    """darkening of the floor under the table"""
    min_gap: float = 0.006
    """smallest distance between the footprints of two objects"""
    edge_margin: float = 0.015
    """smallest distance of a footprint from the edge of its support"""
    cluster_probability: float = 0.6
    """chance that an object is placed right next to another (so that they occlude each other)"""
    cluster_gap: float = 0.03
    """largest footprint distance of a clustered object to its neighbour"""
    floor_band: float = 0.4
    """floor objects stand within this distance of the table's edge"""
    hfov_deg: float = 60.0
    """horizontal field of view of every camera"""
    camera_distance: tuple[float, float] = (0.25, 0.75)
    """horizontal distance range of the cameras beyond the edge of the table"""
    camera_height: tuple[float, float] = (1.0, 1.5)
    """height range of the cameras above the floor"""
    target_lift: tuple[float, float] = (0.0, 0.08)
    """cameras look at a point this far above the table top"""
    look_jitter: float = 0.1
    """horizontal jitter of the look-at point"""
    roll_deg: float = 4.0
    """largest camera roll"""
    floor_look_probability: float = 0.1
    """chance that a camera with a clear view of a floor object looks at it rather than at the table"""
    min_floor_views: tuple[int, int] = (3, 1)
    """at least this many (train, test) cameras look at each floor object"""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB behind everything (only seen through gaps)"""
    gt_alpha_threshold: float = 0.5
    """a pixel gets an instance id where the accumulated opacity exceeds this"""
    min_mask_pixels: int = 16
    """an object is visible in a view (and gets a test mask) with at least this many id-map pixels"""
    num_points3d: int = 5000
    """points in COLMAP points3D.bin (a random subset of the Gaussian means)"""
    render_batch: int = 4
    """cameras rendered per call"""

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.sh_degree not in (0, 1):
            raise ConfigError(f"sh_degree={self.sh_degree} must be 0 or 1")

    @staticmethod
    def preset(name: str, **overrides: Any) -> SynthConfig:
        """``"default"`` (10 objects, ~55k Gaussians, 120 + 12 views at 320x240) or ``"small"`` (7
        objects, ~17k Gaussians, 48 + 6 views at 160x120, for tests), with fields overridden."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        return dataclasses.replace(PRESETS[name], **overrides)


PRESETS: dict[str, SynthConfig] = {
    "default": SynthConfig(),
    "small": SynthConfig(
        num_objects=7,
        width=160,
        height=120,
        num_train_views=48,
        num_test_views=6,
        gaussians_per_object=1000,
        floor_spacing=0.075,
        wall_spacing=0.11,
        furniture_spacing=0.032,
        num_points3d=2000,
        min_mask_pixels=6,
        render_batch=6,
    ),
}


@dataclass
class SynthScene:
    """A generated scene in memory."""

    config: SynthConfig
    gaussians: GaussianScene
    """all Gaussians; ``attributes["instance_id"]`` (N,) int32 in 1..len(instances) and
    ``attributes["normals"]`` (N, 3) float32 outward surface normals"""
    train_cameras: Cameras
    test_cameras: Cameras
    instances: list[Instance]
    """instance ``i`` has id ``i + 1``"""
    prompts: dict[str, dict[str, list[str]]]
    """object name -> {"explicit": [...], "implicit": [...]}"""
    set_queries: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """queries about zero, one or several objects (``realm.sim._prompts.make_set_queries``)"""

    @property
    def cameras(self) -> Cameras:
        """Train then test cameras."""
        return Cameras.concat([self.train_cameras, self.test_cameras])

    @property
    def objects(self) -> list[Instance]:
        return [i for i in self.instances if i.kind == QUERYABLE_KIND]

    @property
    def instance_ids(self) -> np.ndarray:
        return self.gaussians.attributes["instance_id"].cpu().numpy()

    def instance(self, key: str | int) -> Instance:
        for inst in self.instances:
            if inst.name == key or inst.id == key:
                return inst
        raise KeyError(key)


# ----------------------------------------------------------------------------------- choosing objects
def _choose_objects(cfg: SynthConfig, g: np.random.Generator) -> list[tuple[str, str, int]]:
    """[(category, colour name, look-alike group or -1)] for the scene's objects."""
    n = cfg.num_objects
    lookalikes = [c for c, cat in CATEGORIES.items() if cat.lookalike]
    pairs = min(cfg.num_lookalike_pairs, n // 2)
    pair_cats = [lookalikes[i] for i in g.choice(len(lookalikes), size=pairs, replace=False)]
    others = [c for c in CATEGORIES if c not in pair_cats]
    rest = n - 2 * pairs
    if rest > len(others):
        raise ConfigError(
            f"num_objects={n} is more than the catalogue can make distinct ({2 * pairs + len(others)})"
        )
    chosen: list[str] = []
    small_have = sum(c in SMALL_CATEGORIES for c in pair_cats)
    for c in g.permutation([c for c in others if c in SMALL_CATEGORIES]).tolist():
        if small_have < cfg.min_small_objects and len(chosen) < rest:
            chosen.append(c)
            small_have += 1
    floor_ok = [c for c in others if CATEGORIES[c].floor and c not in chosen]
    for c in g.permutation(floor_ok).tolist()[: max(0, min(cfg.num_floor_objects, rest - len(chosen)))]:
        chosen.append(c)
    remaining = [c for c in others if c not in chosen]
    chosen += g.permutation(remaining).tolist()[: rest - len(chosen)]
    used: set[str] = set()
    out: list[tuple[str, str, int]] = []

    def colour(cat: str, avoid: set[str]) -> str:
        opts = [c for c in CATEGORIES[cat].colors if c not in used and c not in avoid]
        opts = opts or [c for c in CATEGORIES[cat].colors if c not in avoid]
        pick = opts[int(g.integers(len(opts)))]
        used.add(pick)
        return pick

    for k, cat in enumerate(pair_cats):
        c0 = colour(cat, set())
        out += [(cat, c0, k), (cat, colour(cat, {c0}), k)]
    out += [(cat, colour(cat, set()), -1) for cat in chosen]
    return out


# ----------------------------------------------------------------------------------- geometry
def _object_parts(spec, cfg: SynthConfig, g: np.random.Generator) -> list[Part]:
    """The object sampled at the spacing that meets its Gaussian budget."""
    probe = build_parts(spec, PROBE_SPACING, rng(0))
    area = sum(pt.surface.area for pt in probe)
    lo, hi = cfg.budget_range
    budget = cfg.gaussians_per_object * float(np.clip(math.sqrt(area / cfg.reference_area), lo, hi))
    return build_parts(spec, math.sqrt(area / budget), g)


def _moved(parts: list[Part], rotation: np.ndarray, translation: np.ndarray) -> list[Part]:
    return [Part(p.surface.transformed(rotation, translation), p.colors, p.gloss, p.shaded) for p in parts]


@dataclass
class _Built:
    name: str
    category: str
    kind: str
    parts: list[Part]
    color: np.ndarray
    color_name: str | None = None
    support: str | None = None


def generate_scene(config: SynthConfig) -> SynthScene:
    """Build the scene of ``config`` in memory (no rendering). Deterministic in ``config``."""
    cfg = config
    base = rng(cfg.seed)
    g_room, g_choice, g_objects, g_place, g_train, g_test = (
        rng(s) for s in base.integers(0, 2**63 - 1, size=6)
    )

    pieces, table, rug = lay.build_room(
        g_room,
        size=cfg.room_size,
        wall_height=cfg.wall_height,
        floor_spacing=cfg.floor_spacing,
        wall_spacing=cfg.wall_spacing,
        furniture_spacing=cfg.furniture_spacing,
    )
    choice = _choose_objects(cfg, g_choice)
    specs, parts = [], []
    group_params: dict[int, dict] = {}
    for cat, colour, group in choice:
        spec = draw_spec(cat, colour, g_objects)
        if group >= 0:  # look-alikes share every parameter but their colour
            if group in group_params:
                spec.params = {**group_params[group], "tint": spec.params["tint"]}
            else:
                group_params[group] = spec.params
        specs.append(spec)
        parts.append(_object_parts(spec, cfg, g_objects))

    floor_candidates = [i for i, (cat, _, grp) in enumerate(choice) if CATEGORIES[cat].floor and grp < 0]
    on_floor = set(floor_candidates[: cfg.num_floor_objects])
    supports = lay.support_surfaces(table, rug, floor_band=cfg.floor_band)
    on = [1 if i in on_floor else 0 for i in range(len(specs))]
    footprints = [lay.footprint(p, FOOTPRINT_CELL) for p in parts]
    placements = lay.place_objects(
        footprints,
        supports,
        on,
        g_place,
        min_gap=cfg.min_gap,
        edge_margin=cfg.edge_margin,
        cluster_probability=cfg.cluster_probability,
        cluster_gap=cfg.cluster_gap,
    )

    names: set[str] = set()
    built: list[_Built] = [_Built(p.name, p.category, p.kind, p.parts, np.zeros(3)) for p in pieces]
    shadows: dict[str, list[np.ndarray]] = {"table": [], "floor": []}
    for spec, pts, plc, fp in zip(specs, parts, placements, footprints, strict=True):
        rot = lay.rot_z(plc.yaw)
        world = _moved(pts, rot, np.array([plc.xy[0], plc.xy[1], plc.z]))
        name = f"{spec.color}_{spec.category}"
        assert name not in names, name
        names.add(name)
        shadows[plc.support].append(fp @ rot[:2, :2].T + plc.xy)
        built.append(
            _Built(name, spec.category, QUERYABLE_KIND, world, spec.params["tint"], spec.color, plc.support)
        )

    # ---- Gaussians
    means, quats, log_scales, colors, gloss, ids, normals = [], [], [], [], [], [], []
    for k, b in enumerate(built):
        for pt in b.parts:
            ts = cfg.tangent_scale if b.kind == QUERYABLE_KIND else cfg.coarse_tangent_scale
            m, q, ls = flat_gaussians(
                pt.surface, tangent_scale=ts, normal_scale=cfg.normal_scale, min_thickness=cfg.min_thickness
            )
            col = pt.colors
            if pt.shaded:
                col = shade(
                    pt.surface.normals,
                    col,
                    light_dirs=LIGHT_DIRS,
                    light_strengths=np.array(cfg.light_strengths),
                    ambient=cfg.ambient,
                )
            if b.name in ("table", "floor", "rug"):
                up = pt.surface.normals[:, 2] > 0.9
                support = "table" if b.name == "table" else "floor"
                f = lay.contact_shadow(
                    m,
                    shadows[support],
                    radius=cfg.contact_shadow_radius,
                    strength=cfg.contact_shadow_strength,
                )
                if support == "floor":
                    f = f * lay.under_table_shadow(m, table, strength=cfg.table_shadow_strength)
                col = np.where(up[:, None], col * f[:, None], col)
            means.append(m)
            quats.append(q)
            log_scales.append(ls)
            colors.append(col)
            gloss.append(np.full(len(m), pt.gloss))
            normals.append(pt.surface.normals)
            ids.append(np.full(len(m), k + 1, np.int32))
        if b.kind != QUERYABLE_KIND:
            b.color = np.concatenate([pt.colors for pt in b.parts]).mean(0)
    m_all = np.concatenate(means)
    col_all = np.concatenate(colors)
    gl = np.concatenate(gloss) * cfg.view_dependence
    n_all = np.concatenate(normals)
    k_sh = (cfg.sh_degree + 1) ** 2
    sh = np.zeros((len(m_all), k_sh, 3))
    sh[:, 0] = (col_all - 0.5 * gl[:, None] - 0.5) / SH_C0
    if cfg.sh_degree >= 1:
        # rgb += gl * (-n . d), d the unit direction from the camera: brightest when facing the camera
        coef = np.stack([n_all[:, 1], -n_all[:, 2], n_all[:, 0]], 1) * (gl / SH_C1)[:, None]
        sh[:, 1:4] = coef[:, :, None]
    id_all = np.concatenate(ids)
    gaussians = GaussianScene(
        means=torch.from_numpy(m_all.astype(np.float32)),
        quats=torch.from_numpy(np.concatenate(quats).astype(np.float32)),
        log_scales=torch.from_numpy(np.concatenate(log_scales).astype(np.float32)),
        opacity_logits=torch.full(
            (len(m_all),), math.log(cfg.opacity / (1 - cfg.opacity)), dtype=torch.float32
        ),
        sh=torch.from_numpy(sh.astype(np.float32)),
        attributes={
            "instance_id": torch.from_numpy(id_all),
            "normals": torch.from_numpy(n_all.astype(np.float32)),
        },
        meta={"source": "realm.sim", "seed": cfg.seed},
    )

    instances = []
    for k, b in enumerate(built):
        sel = m_all[id_all == k + 1]
        lo, hi = sel.min(0), sel.max(0)
        instances.append(
            Instance(
                id=k + 1,
                name=b.name,
                category=b.category,
                kind=b.kind,
                color=tuple(round(float(c), 4) for c in b.color),
                num_gaussians=int(len(sel)),
                bbox_min=tuple(round(float(c), 5) for c in lo),
                bbox_max=tuple(round(float(c), 5) for c in hi),
                center=tuple(round(float(c), 5) for c in (lo + hi) / 2),
                color_name=b.color_name,
                support=b.support,
            )
        )

    on_table = [np.array(i.center[:2]) for i in instances if i.support == "table"]
    target = np.array([*(np.mean(on_table, 0) if on_table else np.zeros(2)), table.top_z])
    on_floor_centres = [np.array([*i.center[:2], rug.z]) for i in instances if i.support == "floor"]
    n_train, n_test = cfg.num_train_views, cfg.num_test_views
    common = dict(
        target=target,
        table=table,
        distance=cfg.camera_distance,
        height=cfg.camera_height,
        look_jitter=cfg.look_jitter,
        target_lift=cfg.target_lift,
        roll_deg=cfg.roll_deg,
        width=cfg.width,
        height_px=cfg.height,
        hfov_deg=cfg.hfov_deg,
        side_targets=on_floor_centres,
        side_look_probability=cfg.floor_look_probability,
    )
    train = lay.orbit_cameras(
        g_train,
        n_train,
        handheld=True,
        min_side_views=cfg.min_floor_views[0],
        names=[f"frame_{i:05d}.png" for i in range(n_train)],
        **common,
    )
    test = lay.orbit_cameras(
        g_test,
        n_test,
        handheld=False,
        min_side_views=cfg.min_floor_views[1],
        names=[f"frame_{n_train + i:05d}.png" for i in range(n_test)],
        **common,
    )

    facts = [
        ObjectFacts(i.name, i.category, i.color_name or "", np.array(i.center), i.support or "table")
        for i in instances
        if i.kind == QUERYABLE_KIND
    ]
    prompts = make_prompts(facts)
    return SynthScene(cfg, gaussians, train, test, instances, prompts, make_set_queries(facts, prompts))


# ----------------------------------------------------------------------------------- writing
def _config_json(cfg: SynthConfig) -> dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "generator": "realm.sim", "config": dataclasses.asdict(cfg)}


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")


def write_scene(
    synth: SynthScene,
    out_dir: str | Path,
    *,
    render_backend: str = "auto",
    device: str = "auto",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Render every view of ``synth`` and write the scene folder ``out_dir`` (layout: docs/SYNTH.md).

    Atomic: everything is written into a temporary folder beside ``out_dir`` that is renamed into place
    at the end (an existing ``out_dir`` is replaced only with ``overwrite``). Returns ``out_dir``.
    """
    from realm.scene import PointCloud, write_colmap, write_ply

    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ConfigError(f"{out} already exists (pass overwrite=True / --overwrite to replace it)")
    cfg = synth.config
    dev = resolve_device(device)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    os.chmod(tmp, 0o777 & ~umask())  # mkdtemp makes 0700; the scene folder gets the umask's mode
    try:
        ids = synth.instance_ids.astype(np.int32)
        write_ply(tmp / "point_cloud.ply", synth.gaussians, layout="inria")
        np.save(tmp / "gaussian_ids.npy", ids)
        cams = synth.cameras
        g = rng(cfg.seed + 1)
        n = synth.gaussians.num_gaussians
        pick = np.sort(g.choice(n, size=min(cfg.num_points3d, n), replace=False))
        rgb = (np.clip(synth.gaussians.base_colors[pick].numpy(), 0, 1) * 255 + 0.5).astype(np.uint8)
        write_colmap(
            tmp / "sparse" / "0",
            cams,
            points=PointCloud(synth.gaussians.means[pick].numpy().astype(np.float64), rgb),
        )
        n_train = len(synth.train_cameras)
        split = {"train": list(synth.train_cameras.names), "test": list(synth.test_cameras.names)}
        _write_json(tmp / "split.json", split)
        _write_json(tmp / "instances.json", [i.to_json() for i in synth.instances])
        _write_json(tmp / "prompts.json", synth.prompts)
        _write_json(tmp / "queries.json", set_queries_json(synth.set_queries))
        _write_json(tmp / "synth.json", _config_json(cfg))
        objects = {i.id: i.name for i in synth.objects}
        scene = synth.gaussians.to(dev)
        views = render_views(
            scene,
            cams,
            num_instances=len(synth.instances),
            alpha_threshold=cfg.gt_alpha_threshold,
            background=cfg.background,
            batch=cfg.render_batch,
            backend=render_backend,
        )
        with _progress(progress, len(cams)) as advance:
            for i, rgb_img, id_map in views:
                name = cams.names[i]
                stem = name[:-4]
                write_png(tmp / "images" / name, rgb_img)
                if i < n_train:
                    shutil.copyfile(tmp / "images" / name, _mkparent(tmp / "images_train" / name))
                write_png(tmp / "gt_ids" / name, id_map)
                if i >= n_train:
                    present, counts = np.unique(id_map, return_counts=True)
                    for k, c in zip(present.tolist(), counts.tolist(), strict=True):
                        if k in objects and c >= cfg.min_mask_pixels:
                            write_png(
                                tmp / "test_mask" / stem / f"{objects[k]}.png",
                                np.where(id_map == k, 255, 0).astype(np.uint8),
                            )
                advance()
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
            os.replace(out, trash / out.name)
            os.replace(tmp, out)
            shutil.rmtree(trash)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _mkparent(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


class _progress:
    """A rich progress bar over the rendered views (or nothing)."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total

    def __enter__(self):
        if not self.enabled:
            return lambda: None
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

        from realm._progress import Progress

        self.bar = Progress(
            TextColumn("rendering views"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            transient=True,
        )
        self.bar.__enter__()
        task = self.bar.add_task("render", total=self.total)
        return lambda: self.bar.advance(task)

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self.bar.__exit__(*exc)
