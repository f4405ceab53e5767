"""Association of per-view instance masks into global objects through the 3D Gaussians.

In the spirit of Gaga's 3D-aware memory bank: each mask is represented by the Gaussians that form
the visible surface under it (a Gaussian whose projected centre falls inside the mask and whose camera
depth agrees with the rendered depth there). A bank keeps, per global object, votes over Gaussians.
Each mask joins the object that owns most of its already-labelled Gaussians, or opens a new object.
Objects that keep appearing inside one mask, and are rarely seen apart, are merged. A second pass
re-assigns every mask against the grown bank, so early views are not disadvantaged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from realm.field._config import AssociationConfig
from realm.scene import Cameras, GaussianScene


@dataclass(frozen=True)
class SurfaceSample:
    """The Gaussians a view sees on its front surface, and the mask label under each."""

    gaussians: np.ndarray
    """(M,) int64 indices of visible Gaussians."""
    labels: np.ndarray
    """(M,) int32 per-view mask id under each (0 = no mask)."""


@dataclass(frozen=True)
class Association:
    """Globally consistent ids for every view, plus the id -> Gaussian-set bank."""

    id_maps: list[np.ndarray]
    """Per view (H, W) int32 global ids (0 = unlabelled / ignored)."""
    num_objects: int
    """Global ids run from 1 to ``num_objects``."""
    gaussian_sets: dict[int, np.ndarray]
    """Global id -> indices of the Gaussians the bank assigns to it."""
    mask_assignment: list[dict[int, int]]
    """Per view: per-view mask id -> global id (0 when the mask was dropped)."""


def project_points(means: torch.Tensor, cameras: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of (N, 3) world points: returns uv (C, N, 2) pixels and z (C, N)."""
    dev = means.device
    w2c = cameras.viewmats(dev)  # (C, 4, 4)
    pc = torch.einsum("cij,nj->cni", w2c[:, :3, :3], means) + w2c[:, None, :3, 3]
    z = pc[..., 2]
    zs = z.clamp_min(1e-9)
    fx, fy, cx, cy = (
        torch.as_tensor(getattr(cameras, a), dtype=torch.float32, device=dev)
        for a in ("fx", "fy", "cx", "cy")
    )
    u = fx[:, None] * pc[..., 0] / zs + cx[:, None]
    v = fy[:, None] * pc[..., 1] / zs + cy[:, None]
    return torch.stack([u, v], -1), z


@torch.no_grad()
def surface_samples(
    scene: GaussianScene,
    camera: Cameras,
    mask_ids: np.ndarray,
    *,
    cfg: AssociationConfig = AssociationConfig(),
    backend: str = "auto",
) -> SurfaceSample:
    """The Gaussians on the visible surface of one view (camera of the same size as ``mask_ids``)."""
    from realm.render import render

    assert len(camera) == 1, len(camera)
    h, w = mask_ids.shape
    assert (int(camera.width[0]), int(camera.height[0])) == (w, h), (
        camera.width,
        camera.height,
        mask_ids.shape,
    )
    out = render(scene, camera, rgb=False, depth="expected", backend=backend)
    depth = out.depth[0, ..., 0]
    alpha = out.alpha[0, ..., 0]
    uv, z = project_points(scene.means, camera)
    uv, z = uv[0], z[0]
    px = torch.floor(uv[:, 0]).long()
    py = torch.floor(uv[:, 1]).long()
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h) & (z > 1e-6)
    idx = torch.nonzero(inside).squeeze(1)
    px, py, z = px[idx], py[idx], z[idx]
    d = depth[py, px]
    ok = (alpha[py, px] >= cfg.min_alpha) & ((z - d).abs() <= cfg.depth_tolerance * d)
    idx, px, py = idx[ok], px[ok], py[ok]
    labels = torch.as_tensor(mask_ids, device=idx.device)[py, px]
    return SurfaceSample(gaussians=idx.cpu().numpy(), labels=labels.cpu().numpy().astype(np.int32))


def view_order(cameras: Cameras) -> list[int]:
    """Greedy nearest-neighbour chain over camera centres (consecutive views overlap)."""
    c = cameras.centers
    n = len(c)
    if n == 0:
        return []
    left = set(range(1, n))
    order = [0]
    while left:
        last = c[order[-1]]
        nxt = min(left, key=lambda j: float(np.sum((c[j] - last) ** 2)))
        order.append(nxt)
        left.remove(nxt)
    return order


class _Bank:
    """Votes (N, G) of Gaussians for global objects, grown on demand."""

    def __init__(self, n: int):
        self.votes = np.zeros((n, 16), np.float32)
        self.count = 0

    def new_object(self) -> int:
        if self.count == self.votes.shape[1]:
            self.votes = np.concatenate([self.votes, np.zeros_like(self.votes)], axis=1)
        self.count += 1
        return self.count - 1

    def owners(self, gaussians: np.ndarray) -> np.ndarray:
        """Current owner of each Gaussian (-1 when unlabelled)."""
        v = self.votes[gaussians, : self.count]
        if self.count == 0:
            return np.full(len(gaussians), -1)
        own = v.argmax(1)
        own[v.max(1) <= 0] = -1
        return own


def _match(bank: _Bank, gaussians: np.ndarray, cfg: AssociationConfig) -> tuple[int, list[int]]:
    """Best object for a mask's Gaussians (-1 = none) and the objects that co-occur in it."""
    own = bank.owners(gaussians)
    lab = own[own >= 0]
    if len(lab) < cfg.min_labelled_share * len(gaussians) or len(lab) == 0:
        return -1, []
    counts = np.bincount(lab, minlength=bank.count)
    best = int(counts.argmax())
    shares = counts / len(lab)
    co = [int(g) for g in np.nonzero(shares >= cfg.merge_share)[0]]
    return best, co


def _merge_roots(co: np.ndarray, sep: np.ndarray, count: int, cfg: AssociationConfig) -> list[int]:
    """Union-find over object pairs that co-occur in masks much more often than they are seen apart."""
    parent = list(range(count))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in zip(*np.nonzero(co), strict=True):
        if co[a, b] >= cfg.merge_min_cooccur and co[a, b] > cfg.merge_ratio * sep[a, b]:
            parent[find(int(b))] = find(int(a))
    return [find(g) for g in range(count)]


def associate(
    scene: GaussianScene,
    cameras: Cameras,
    masks: Sequence[np.ndarray],
    *,
    cfg: AssociationConfig = AssociationConfig(),
    backend: str = "auto",
    progress: bool = False,
) -> Association:
    """Make per-view mask ids (arbitrary per view) globally consistent.

    Args:
        scene: the Gaussians (geometry is only read).
        cameras: C views; each is resized to its mask's resolution.
        masks: C id maps (H, W) int, 0 = no mask, ids arbitrary per view.
    """
    assert len(masks) == len(cameras), (len(masks), len(cameras))
    samples: list[SurfaceSample] = []
    it = range(len(cameras))
    if progress:
        from rich.progress import track

        it = track(it, description="association: visible surfaces")
    for v in it:
        h, w = masks[v].shape
        samples.append(
            surface_samples(scene, cameras[v].resized_to(w, h), masks[v], cfg=cfg, backend=backend)
        )

    # per view: per-view mask id -> Gaussian indices (masks with too few visible Gaussians are skipped)
    per_view: list[dict[int, np.ndarray]] = []
    for s in samples:
        d: dict[int, np.ndarray] = {}
        if len(s.labels):
            order = np.argsort(s.labels, kind="stable")
            labs, starts = np.unique(s.labels[order], return_index=True)
            for lab, chunk in zip(labs, np.split(s.gaussians[order], starts[1:]), strict=True):
                if lab > 0 and len(chunk) >= cfg.min_mask_gaussians:
                    d[int(lab)] = chunk
        per_view.append(d)

    order = view_order(cameras)
    n = scene.num_gaussians
    bank = _Bank(n)
    assign: list[dict[int, int]] = [{} for _ in masks]
    for p in range(max(1, cfg.passes)):
        new_bank = _Bank(n) if p > 0 else bank
        if p > 0:
            new_bank.votes = np.zeros_like(bank.votes)
            new_bank.count = bank.count
        co = np.zeros((0, 0))
        sep = np.zeros((0, 0))
        for v in order:
            view_objs: list[int] = []
            for lab, gs in per_view[v].items():
                best, cooc = _match(bank, gs, cfg)
                if best < 0:
                    best = new_bank.new_object()
                    if p > 0:  # keep both banks the same width
                        while bank.count < new_bank.count:
                            bank.new_object()
                new_bank.votes[gs, best] += 1.0
                assign[v][lab] = best
                view_objs.append(best)
                g = max(new_bank.count, bank.count)
                if co.shape[0] < g:
                    co = np.pad(co, ((0, g - co.shape[0]), (0, g - co.shape[0])))
                    sep = np.pad(sep, ((0, g - sep.shape[0]), (0, g - sep.shape[0])))
                for a in cooc:
                    for b in cooc:
                        if a < b:
                            co[a, b] += 1
            uniq = sorted(set(view_objs))
            for i, a in enumerate(uniq):
                for b in uniq[i + 1 :]:
                    sep[a, b] += 1
        bank = new_bank
        # merge objects that co-occur inside masks much more often than they are seen apart
        roots = _merge_roots(co, sep, bank.count, cfg)
        if any(r != g for g, r in enumerate(roots)):
            merged = np.zeros_like(bank.votes)
            for g, r in enumerate(roots):
                merged[:, r] += bank.votes[:, g]
            bank.votes = merged
            assign = [{lab: roots[g] for lab, g in a.items()} for a in assign]

    # final Gaussian sets; drop objects that own too few Gaussians; renumber 1..G
    owners = bank.owners(np.arange(n))
    sizes = np.bincount(owners[owners >= 0], minlength=bank.count)
    keep = [g for g in range(bank.count) if sizes[g] >= cfg.min_object_gaussians]
    new_id = {g: i + 1 for i, g in enumerate(keep)}
    gaussian_sets = {new_id[g]: np.nonzero(owners == g)[0] for g in keep}
    mask_assignment = [{lab: new_id.get(g, 0) for lab, g in a.items()} for a in assign]
    id_maps = []
    for v, m in enumerate(masks):
        lut = np.zeros(int(m.max()) + 1 if m.size else 1, np.int32)
        for lab, gid in mask_assignment[v].items():
            lut[lab] = gid
        id_maps.append(lut[m])
    return Association(
        id_maps=id_maps, num_objects=len(keep), gaussian_sets=gaussian_sets, mask_assignment=mask_assignment
    )


def compact_ids(masks: Sequence[np.ndarray]) -> tuple[list[np.ndarray], int, dict[int, int]]:
    """For already-associated masks: renumber the ids used anywhere to 1..G (0 stays 0)."""
    used = sorted({int(x) for m in masks for x in np.unique(m) if x > 0})
    mapping = {old: i + 1 for i, old in enumerate(used)}
    top = max(used) if used else 0
    lut = np.zeros(top + 1, np.int32)
    for old, new in mapping.items():
        lut[old] = new
    return [lut[m] for m in masks], len(used), mapping
