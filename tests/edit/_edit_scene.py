"""A tiny hand-made scene for the edit tests: a back wall, a target box, an occluder in front of it.

World: z up; the cameras stand at y = -3 and look along +y at the target. Instance ids: wall 0,
target 1, occluder 2.
"""

from __future__ import annotations

import numpy as np
import torch

from realm.scene import Cameras, GaussianScene
from realm.scene._cameras import look_at
from realm.scene._gaussians import SH_C0

WALL, TARGET, OCCLUDER = 0, 1, 2
WALL_RGB = (0.30, 0.40, 0.65)
TARGET_RGB = (0.85, 0.15, 0.10)
OCCLUDER_RGB = (0.15, 0.70, 0.20)


def _block(rng, n, center, size, rgb, inst, *, scale, opacity_logit, sh_k, rest_std):
    means = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.asarray(size) + np.asarray(center)
    quats = rng.normal(size=(n, 4))
    log_scales = np.log(np.full((n, 3), scale)) + rng.normal(0, 0.1, size=(n, 3))
    colors = np.clip(np.asarray(rgb) + rng.normal(0, 0.03, size=(n, 3)), 0, 1)
    sh = np.zeros((n, sh_k, 3))
    sh[:, 0] = (colors - 0.5) / SH_C0
    sh[:, 1:] = rng.normal(0, rest_std, size=(n, sh_k - 1, 3))
    return means, quats, log_scales, np.full(n, opacity_logit), sh, np.full(n, inst)


def make_scene(*, with_target: bool = True, sh_degree: int = 1, seed: int = 0) -> GaussianScene:
    rng = np.random.default_rng(seed)
    k = (sh_degree + 1) ** 2
    xs, zs = np.meshgrid(np.linspace(-1.6, 1.6, 49), np.linspace(-0.5, 1.5, 31))
    nw = xs.size
    wall_means = np.stack([xs.ravel(), np.full(nw, 1.0), zs.ravel()], 1)
    wall_sh = np.zeros((nw, k, 3))
    wall_sh[:, 0] = (np.asarray(WALL_RGB) - 0.5) / SH_C0
    parts = [
        (
            wall_means,
            np.tile([1.0, 0, 0, 0], (nw, 1)),
            np.tile(np.log([0.05, 0.01, 0.05]), (nw, 1)),
            np.full(nw, 5.0),
            wall_sh,
            np.full(nw, WALL),
        )
    ]
    target = _block(
        rng,
        700,
        (0.25, 0.3, 0.5),
        (0.6, 0.3, 0.7),
        TARGET_RGB,
        TARGET,
        scale=0.045,
        opacity_logit=4.0,
        sh_k=k,
        rest_std=0.05,
    )
    occluder = _block(
        rng,
        400,
        (-0.12, -0.4, 0.45),
        (0.2, 0.1, 0.8),
        OCCLUDER_RGB,
        OCCLUDER,
        scale=0.04,
        opacity_logit=6.0,
        sh_k=k,
        rest_std=0.0,
    )
    # the target sits between the wall and the occluder in the row order, so removal must keep order
    parts += ([target] if with_target else []) + [occluder]
    cols = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    f = torch.float32
    return GaussianScene(
        means=torch.tensor(cols[0], dtype=f),
        quats=torch.tensor(cols[1], dtype=f),
        log_scales=torch.tensor(cols[2], dtype=f),
        opacity_logits=torch.tensor(cols[3], dtype=f),
        sh=torch.tensor(cols[4], dtype=f),
        attributes={"instance_id": torch.tensor(cols[5], dtype=torch.int32)},
        meta={"source": "tests/edit hand-made scene"},
    )


def make_cameras(width: int = 64, height: int = 48) -> Cameras:
    eyes = [(-0.6, -3.0, 0.6), (0.0, -3.0, 0.5), (0.6, -3.0, 0.4)]
    w2c = np.stack([look_at(np.array(e), np.array([0.1, 0.3, 0.5])) for e in eyes])
    f = 1.1 * width
    return Cameras(world_to_cam=w2c, fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height)


def assert_untouched(original: GaussianScene, result) -> None:
    """Every row the result says is untouched is a bit-identical copy of its source row, the kept
    original rows are in their original order, and modified/new rows are the only others."""
    out = result.scene
    src = result.source_index
    keep = result.untouched
    kept_src = src[keep]
    assert bool((kept_src[1:] > kept_src[:-1]).all()), "kept rows changed order"
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        a, b = getattr(out, name)[keep], getattr(original, name)[kept_src]
        assert a.dtype == b.dtype and torch.equal(a, b), name
    assert set(out.attributes) == set(original.attributes)
    for name, value in original.attributes.items():
        assert torch.equal(out.attributes[name][keep], value[kept_src]), name
    # rows kept in place are also exactly where the source index says: the non-target rows in order
    assert bool((src[src >= 0][1:] > src[src >= 0][:-1]).all())
