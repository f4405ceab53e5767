"""A small hand-made synthetic scene for identity-field and agent tests: a ground plane and eight
coloured spheres (two of them touching), with ground-truth ids and orbiting cameras."""

from __future__ import annotations

import numpy as np
import torch

from realm.scene import Cameras, GaussianScene
from realm.scene._cameras import look_at

SH_C0 = 0.28209479177387814
COLORS = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 0.5, 0], [0.3, 0.2, 0.8]]


def spheres_scene(
    per_sphere: int = 900, ground: int = 4000, seed: int = 0
) -> tuple[GaussianScene, np.ndarray]:
    """(scene, per-Gaussian ground-truth ids): id 1 = ground, ids 2..9 = spheres."""
    g = np.random.default_rng(seed)
    pts, cols, ids = [], [], []
    xy = g.uniform(-2, 2, size=(ground, 2))
    pts.append(np.c_[xy, np.zeros(ground)])
    cols.append(np.tile([0.5, 0.5, 0.5], (ground, 1)))
    ids.append(np.full(ground, 1))
    for k in range(8):
        a = k / 8 * 2 * np.pi
        c = (
            np.array([1.2 * np.cos(a), 1.2 * np.sin(a), 0.3])
            if k < 6
            else np.array([0.6 * (k - 6.5), 0, 0.3])
        )
        v = g.normal(size=(per_sphere, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        pts.append(c + 0.28 * v)
        cols.append(np.tile(COLORS[k], (per_sphere, 1)))
        ids.append(np.full(per_sphere, k + 2))
    means = np.concatenate(pts).astype(np.float32)
    rgb = np.concatenate(cols).astype(np.float32)
    n = len(means)
    scene = GaussianScene(
        means=torch.tensor(means),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), float(np.log(0.035))),
        opacity_logits=torch.full((n,), 3.0),
        sh=torch.tensor((rgb - 0.5) / SH_C0)[:, None, :],
    )
    return scene, np.concatenate(ids)


def orbit(
    k: int, radius: float, offset: float, *, width: int = 128, height: int = 96, prefix: str = "v"
) -> Cameras:
    angles = np.linspace(0, 2 * np.pi, k, endpoint=False) + offset
    w2c = [
        look_at(
            np.array([radius * np.cos(a), radius * np.sin(a), 1.5 + 0.5 * np.sin(3 * a)]),
            np.array([0, 0, 0.2]),
        )
        for a in angles
    ]
    f = 0.8 * width
    return Cameras(
        np.stack(w2c),
        f,
        f,
        width / 2,
        height / 2,
        width,
        height,
        names=[f"{prefix}{i:03d}" for i in range(k)],
    )


def simulated_views():
    """The spheres scene seen from 32 orbiting training and 5 held-out cameras: (scene, ids, train,
    test, ground-truth id maps of both, SIMULATED masks of the training views)."""
    from realm.agent import GroundTruthOracle
    from realm.sim import simulate_instance_masks

    scene, gid = spheres_scene()
    train, test = orbit(32, 4.0, 0.0), orbit(5, 3.5, 0.3, prefix="t")
    oracle = GroundTruthOracle(scene, torch.as_tensor(gid))
    gt_train, gt_test = oracle.id_maps(train), oracle.id_maps(test)
    masks = [
        simulate_instance_masks(g, seed=0, view_key=n) for g, n in zip(gt_train, train.names, strict=True)
    ]
    return scene, gid, train, test, gt_train, gt_test, masks
