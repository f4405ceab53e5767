"""Choice of global and local cameras."""

from __future__ import annotations

import numpy as np

from realm._util import rng
from realm.scene import Cameras, look_at


def pose_features(cameras: Cameras, *, direction_weight: float = 1.0) -> np.ndarray:
    """(C, 6) K-means features: camera centres normalised by the rig's spread, plus weighted directions."""
    c = cameras.centers
    scale = float(np.linalg.norm(c - c.mean(0), axis=1).mean()) or 1.0
    return np.concatenate([(c - c.mean(0)) / scale, direction_weight * cameras.forward], axis=1)


def kmeans_representatives(
    cameras: Cameras, n_cluster: int, *, seed: int, direction_weight: float = 1.0
) -> list[int]:
    """Indices of the cameras nearest each K-means cluster centre (scikit-learn), in cluster order."""
    from sklearn.cluster import KMeans

    x = pose_features(cameras, direction_weight=direction_weight)
    k = min(n_cluster, len(cameras))
    km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(x)
    reps: list[int] = []
    for j in range(k):
        members = np.nonzero(km.labels_ == j)[0]
        if len(members) == 0:
            continue
        d = np.linalg.norm(x[members] - km.cluster_centers_[j], axis=1)
        reps.append(int(members[d.argmin()]))
    return sorted(set(reps), key=reps.index)


def random_views(n_cameras: int, k: int, *, seed: int) -> list[int]:
    return [int(i) for i in rng(seed).choice(n_cameras, size=min(k, n_cameras), replace=False)]


def top_by_distinct_ids(id_maps: list[np.ndarray], k: int, *, min_pixels: int) -> list[int]:
    """Positions (into ``id_maps``) of the k maps showing the most distinct ids (stable on ties)."""
    counts = []
    for m in id_maps:
        ids, cnt = np.unique(m[m > 0], return_counts=True)
        counts.append(int((cnt >= min_pixels).sum()))
    order = sorted(range(len(id_maps)), key=lambda i: -counts[i])
    return order[:k]


def closeup_cameras(
    cameras: Cameras,
    source: list[int],
    target_center: np.ndarray,
    target_extent: float,
    *,
    fill: float,
    n: int,
    up: np.ndarray,
) -> Cameras | None:
    """Synthesise ``n`` close-ups: from the given source cameras, move toward the target's centre until
    an object of radius ``target_extent`` spans ``fill`` of the frame, looking at it."""
    if n <= 0 or not source:
        return None
    out = []
    for j in range(n):
        s = cameras[source[j % len(source)]]
        eye = s.centers[0]
        dirv = eye - target_center
        dist = float(np.linalg.norm(dirv)) or 1.0
        fov_half = np.arctan(0.5 * float(min(s.width[0] / s.fx[0], s.height[0] / s.fy[0])))
        want = target_extent / (fill * np.tan(fov_half))
        new_eye = target_center + dirv / dist * min(dist, max(want, 1e-3))
        w2c = look_at(new_eye, target_center, up)
        out.append(
            Cameras(
                world_to_cam=w2c[None],
                fx=s.fx,
                fy=s.fy,
                cx=s.cx,
                cy=s.cy,
                width=s.width,
                height=s.height,
                names=[f"closeup_{j}_{s.names[0]}"],
            )
        )
    return Cameras.concat(out)


def estimate_up(cameras: Cameras) -> np.ndarray:
    """World up estimated from the cameras: minus the mean of their image-down (+y) axes."""
    down = cameras.cam_to_world[:, :3, 1].mean(0)
    n = np.linalg.norm(down)
    return -down / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
