"""Trained-3DGS statistics for a synthetic surfel scene, with exact ground truth kept.

A 3DGS trained from photos is not one flat opaque Gaussian per surface sample: it has several Gaussians
per surface patch, sizes spread over orders of magnitude, many semi-transparent Gaussians, needles,
a few very large faint ones, floaters in free space and view-dependent colour that hides geometry
errors. :func:`trainlike_scene` gives a :func:`realm.sim.generate_scene` scene those statistics while
every Gaussian keeps an exact ground-truth instance id (children inherit their surfel's, floaters get
0 = none, and lie at least ``floater_clearance`` from every surface). See docs/SYNTH.md.

:func:`write_trainlike_scene` turns a written synthetic scene folder into a trained-like one: an ordinary
scene folder (same images, cameras, split, prompts, test masks and ``gt_ids/``, rendered from the clean
scene) whose ``point_cloud.ply`` and ``gaussian_ids.npy`` are the trained-like Gaussians, with the
clean surfel scene kept beside them in ``gt_source/`` (the ground-truth source the simulated models
render their id maps from). A scene trained by ``realm train`` from the same images takes the same
layout.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from realm._util import rng
from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene

GT_SOURCE = "gt_source"
"""Folder of a scene holding the clean surfel scene its ground truth is rendered from."""


@dataclass(frozen=True)
class TrainLikeConfig:
    """How a surfel scene is given trained-3DGS statistics (every share is of the surfel count)."""

    seed: int = 0
    """Seed of every random choice."""
    split: int = 3
    """Each surfel becomes this many children, offset within its footprint (the mixture keeps the
    surfel's tangent covariance, so the surface stays closed)."""
    size_spread: float = 1.0
    """Standard deviation of the natural log of each child's size factor (1.0: sizes spread over about
    two orders of magnitude between the 1st and 99th percentile)."""
    semi_transparent_share: float = 0.4
    """Share of children whose opacity is drawn uniformly from ``semi_transparent_opacity``."""
    semi_transparent_opacity: tuple[float, float] = (0.05, 0.6)
    """Opacity range of the semi-transparent children."""
    needle_share: float = 0.05
    """Share of children stretched into needles (one tangent axis x ``needle_ratio``, the other / it)."""
    needle_ratio: float = 6.0
    """Elongation of a needle."""
    large_share: float = 0.005
    """Share of children grown to very large faint Gaussians (tangent axes x ``large_factor``)."""
    large_factor: float = 10.0
    """Growth of a very large Gaussian."""
    large_opacity: tuple[float, float] = (0.02, 0.2)
    """Opacity range of the very large Gaussians."""
    floater_share: float = 0.01
    """Floaters in free space, as a share of the surfel count (ground-truth id 0)."""
    floater_size: tuple[float, float] = (0.003, 0.05)
    """Range of the floaters' isotropic standard deviation (log-uniform, world units)."""
    floater_opacity: tuple[float, float] = (0.05, 0.8)
    """Opacity range of the floaters."""
    floater_clearance: float = 0.05
    """Floaters lie at least this far (world units) from every surface Gaussian, so 'none' is exact."""
    floater_depth: tuple[float, float] = (0.1, 0.9)
    """With cameras given, a floater lies on the ray from a camera to a random surface Gaussian, at this
    range of shares of the distance (in front of the surfaces, as training leaves them); without
    cameras, anywhere in the scene's bounding box."""
    sh_noise: float = 0.0
    """Standard deviation of random degree-1 SH noise added to every Gaussian (view-dependent colour that
    hides geometry errors; 0 = none). Needs a scene of SH degree >= 1."""


def _tangent_mask(log_scales: torch.Tensor) -> torch.Tensor:
    """(N, 3) bool: the two axes other than the thinnest (the surfel normal)."""
    n = len(log_scales)
    tangent = torch.ones(n, 3, dtype=torch.bool)
    tangent[torch.arange(n), log_scales.argmin(dim=1)] = False
    return tangent


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-4, 1 - 1e-4)
    return np.log(p / (1 - p))


def _children(scene: GaussianScene, cfg: TrainLikeConfig, g: np.random.Generator) -> GaussianScene:
    """Each surfel split in ``cfg.split`` children with spread sizes, opacities, needles, large ones."""
    n, k = scene.num_gaussians, cfg.split
    idx = torch.arange(n).repeat_interleave(k)  # (T,) parent of each child
    t = len(idx)
    sub = scene.subset(idx)
    tangent = _tangent_mask(scene.log_scales)[idx]  # (T, 3)
    tan_f = tangent.to(torch.float32)
    # size factor per child: log-normal; the children's offsets carry the rest of the surfel's variance
    size = np.exp(g.normal(0.0, cfg.size_spread, t) - 0.5 * cfg.size_spread**2) / math.sqrt(k)
    size = np.minimum(size, 1.0)
    ls = sub.log_scales + torch.tensor(np.log(size), dtype=torch.float32)[:, None] * tan_f
    off_std = (
        sub.scales
        * tan_f
        * torch.tensor(np.sqrt(np.maximum(0.0, 1.0 - size**2)), dtype=torch.float32)[:, None]
    )
    noise = torch.tensor(g.normal(size=(t, 3)), dtype=torch.float32)
    from realm.render import quat_to_rotmat

    offset = torch.einsum("tij,tj->ti", quat_to_rotmat(sub.quats), noise * off_std)
    op = sub.opacities.numpy().copy()
    semi = g.random(t) < cfg.semi_transparent_share
    op[semi] = g.uniform(*cfg.semi_transparent_opacity, int(semi.sum()))
    # needles: one tangent axis longer, the other shorter (same area)
    needle = np.nonzero(g.random(t) < cfg.needle_share)[0]
    if len(needle):
        axes = torch.nonzero(tangent[needle])[:, 1].reshape(-1, 2)  # the two tangent axes per needle
        r = math.log(cfg.needle_ratio)
        rows = torch.as_tensor(needle)
        ls[rows, axes[:, 0]] += r
        ls[rows, axes[:, 1]] -= r
    large = np.nonzero(g.random(t) < cfg.large_share)[0]
    if len(large):
        ls[torch.as_tensor(large)] += math.log(cfg.large_factor) * tan_f[torch.as_tensor(large)]
        op[large] = g.uniform(*cfg.large_opacity, len(large))
    return sub.replace(
        means=sub.means + offset,
        log_scales=ls,
        opacity_logits=torch.tensor(_logit(op), dtype=torch.float32),
    )


def _floaters(
    scene: GaussianScene, count: int, cfg: TrainLikeConfig, g: np.random.Generator, cameras: Cameras | None
) -> np.ndarray:
    """(count, 3) floater positions in free space, at least ``floater_clearance`` from every surface."""
    from scipy.spatial import cKDTree

    pts = scene.means.numpy().astype(np.float64)
    tree = cKDTree(pts)
    lo, hi = pts.min(0), pts.max(0)
    out: list[np.ndarray] = []
    have = 0
    for _ in range(50):
        m = max(4 * (count - have), 16)
        if cameras is not None and len(cameras):
            eye = cameras.centers[g.integers(0, len(cameras), m)]
            target = pts[g.integers(0, len(pts), m)]
            cand = eye + g.uniform(*cfg.floater_depth, m)[:, None] * (target - eye)
        else:
            cand = g.uniform(lo, hi, size=(m, 3))
        d, _ = tree.query(cand)
        cand = cand[d >= cfg.floater_clearance]
        out.append(cand[: count - have])
        have += len(out[-1])
        if have >= count:
            break
    return np.concatenate(out)[:count] if out else np.zeros((0, 3))


def trainlike_scene(
    scene: GaussianScene, cfg: TrainLikeConfig = TrainLikeConfig(), *, cameras: Cameras | None = None
) -> GaussianScene:
    """``scene`` (CPU, ``attributes["instance_id"]`` per Gaussian) with trained-3DGS statistics.

    Children come first, in parent order (child ``j`` of surfel ``i`` is Gaussian ``i * split + j``),
    then the floaters. Every attribute follows its parent; floaters get zeros (``instance_id`` 0 = none).
    ``cameras`` (the training cameras) place the floaters in front of the surfaces.
    """
    if "instance_id" not in scene.attributes:
        raise ConfigError("trainlike_scene: the scene has no per-Gaussian 'instance_id' attribute")
    if cfg.split < 1:
        raise ConfigError(f"TrainLikeConfig.split must be >= 1, got {cfg.split}")
    if cfg.sh_noise > 0 and scene.sh_degree < 1:
        raise ConfigError("TrainLikeConfig.sh_noise needs a scene of SH degree >= 1")
    scene = scene.to("cpu").detached()
    g = rng(cfg.seed)
    kids = _children(scene, cfg, g)
    pos = _floaters(scene, int(round(cfg.floater_share * scene.num_gaussians)), cfg, g, cameras)
    f = len(pos)
    sh_f = torch.zeros(f, *kids.sh.shape[1:])
    sh_f[:, 0] = torch.tensor((g.uniform(0.1, 0.9, (f, 3)) - 0.5) / 0.28209479177387814, dtype=torch.float32)
    sizes = np.exp(g.uniform(*np.log(cfg.floater_size), f))
    attrs = {
        k: torch.cat([v, torch.zeros(f, *v.shape[1:], dtype=v.dtype)]) for k, v in kids.attributes.items()
    }
    quats = torch.tensor(g.normal(size=(f, 4)), dtype=torch.float32)
    out = GaussianScene(
        means=torch.cat([kids.means, torch.tensor(pos, dtype=torch.float32)]),
        quats=torch.cat([kids.quats, quats / quats.norm(dim=1, keepdim=True)]),
        log_scales=torch.cat(
            [kids.log_scales, torch.tensor(np.log(sizes), dtype=torch.float32)[:, None].repeat(1, 3)]
        ),
        opacity_logits=torch.cat(
            [
                kids.opacity_logits,
                torch.tensor(_logit(g.uniform(*cfg.floater_opacity, f)), dtype=torch.float32),
            ]
        ),
        sh=torch.cat([kids.sh, sh_f]),
        attributes=attrs,
        meta={**scene.meta, "trainlike": asdict(cfg), "trainlike_source_gaussians": scene.num_gaussians},
    )
    if cfg.sh_noise > 0:
        sh = out.sh.clone()
        sh[:, 1:4] += torch.tensor(g.normal(0.0, cfg.sh_noise, sh[:, 1:4].shape), dtype=torch.float32)
        out = out.replace(sh=sh)
    return out


def write_trainlike_scene(
    source: str | Path,
    out_dir: str | Path,
    cfg: TrainLikeConfig = TrainLikeConfig(),
    *,
    overwrite: bool = False,
) -> Path:
    """Copy the synthetic scene folder ``source`` to ``out_dir`` with trained-like Gaussians (module
    docstring): ``point_cloud.ply`` / ``gaussian_ids.npy`` replaced, the originals moved to
    ``gt_source/``, ``trainlike.json`` recording the config. Atomic, like :func:`realm.sim.write_scene`."""
    from realm.scene import load_scene, write_ply

    src, out = Path(source), Path(out_dir)
    for name in ("point_cloud.ply", "gaussian_ids.npy", "split.json"):
        if not (src / name).is_file():
            raise ConfigError(f"{src}: not a synthetic scene folder (no {name})")
    if out.exists() and not overwrite:
        raise ConfigError(f"{out} already exists (pass overwrite=True to replace it)")
    loaded = load_scene(src)
    gids = np.load(src / "gaussian_ids.npy").astype(np.int64)
    g = loaded.gaussians
    g = g.replace(attributes={**g.attributes, "instance_id": torch.as_tensor(gids)})
    train = [n for n in json.loads((src / "split.json").read_text())["train"]]
    names = list(loaded.cameras.names)
    cams = loaded.cameras[[i for i, n in enumerate(names) if n in set(train)]]
    tl = trainlike_scene(g, cfg, cameras=cams)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        shutil.copytree(src, tmp, dirs_exist_ok=True, ignore=shutil.ignore_patterns(GT_SOURCE))
        (tmp / GT_SOURCE).mkdir()
        shutil.move(tmp / "point_cloud.ply", tmp / GT_SOURCE / "point_cloud.ply")
        shutil.move(tmp / "gaussian_ids.npy", tmp / GT_SOURCE / "gaussian_ids.npy")
        ids = tl.attributes["instance_id"].numpy().astype(np.int32)
        tl = tl.replace(
            attributes={k: v for k, v in tl.attributes.items() if k == "normals"}
            | {"instance_id": torch.as_tensor(ids)}
        )
        write_ply(tmp / "point_cloud.ply", tl, layout="inria")
        np.save(tmp / "gaussian_ids.npy", ids)
        (tmp / "trainlike.json").write_text(
            json.dumps({"format_version": 1, "config": asdict(cfg)}, indent=2) + "\n"
        )
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def ground_truth_source(root: str | Path) -> Path | None:
    """The ``gt_source/`` folder of a trained-like (or trained) scene, None for a plain synthetic one."""
    p = Path(root) / GT_SOURCE
    return p if (p / "point_cloud.ply").is_file() and (p / "gaussian_ids.npy").is_file() else None
