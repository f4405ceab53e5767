"""Association of per-view instance masks into global objects through the 3D Gaussians.

In the spirit of Gaga's 3D-aware memory bank, masks are linked through the Gaussians they cover
rather than through 2D tracking: every Gaussian on a view's visible surface records the mask it lies
in; neighbouring Gaussians that keep lying in the same mask across views belong to one object. The
result is a globally consistent id map per view plus the id -> Gaussian-set bank. See :func:`associate`.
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


def surface_from_weights(
    weights, mask_ids: np.ndarray, *, cfg: AssociationConfig = AssociationConfig()
) -> SurfaceSample:
    """The Gaussians of one view that put most of their blend weight into one mask.

    ``weights``: the view's :class:`realm.render._weights.BlendWeights` (same size as ``mask_ids``).
    A Gaussian gets the mask that holds at least ``weight_share`` of its weight in the view, provided
    that is at least ``min_weight_mass`` (pixel units); other Gaussians are not on the visible surface.
    """
    h, w = mask_ids.shape
    assert (weights.width, weights.height) == (w, h), (weights.width, weights.height, mask_ids.shape)
    m = torch.as_tensor(mask_ids.reshape(-1).astype(np.int64), device=weights.rows.device)
    lab = m[weights.rows]
    n = weights.num_gaussians
    total = torch.zeros(n, device=lab.device).index_add_(0, weights.cols, weights.vals)
    sel = lab > 0
    lmax = int(m.max()) + 1 if m.numel() else 1
    key = weights.cols[sel] * lmax + lab[sel]
    uk, inv = torch.unique(key, return_inverse=True)
    mass = torch.zeros(len(uk), device=lab.device).index_add_(0, inv, weights.vals[sel])
    g = uk // lmax
    ok = (mass >= cfg.min_weight_mass) & (mass >= cfg.weight_share * total[g])
    return SurfaceSample(gaussians=g[ok].cpu().numpy(), labels=(uk[ok] % lmax).cpu().numpy().astype(np.int32))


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


def _links(labels: np.ndarray, pairs: np.ndarray, cfg: AssociationConfig, chunk: int = 1 << 18) -> np.ndarray:
    """Boolean per pair (i, j): the two Gaussians lie in the same mask in most of their common views."""
    keep = np.zeros(len(pairs), bool)
    for s0 in range(0, len(pairs), chunk):
        p = pairs[s0 : s0 + chunk]
        li, lj = labels[p[:, 0]], labels[p[:, 1]]  # (P, V)
        both = (li > 0) & (lj > 0)
        common = both.sum(1)
        agree = ((li == lj) & both).sum(1)
        keep[s0 : s0 + chunk] = (common >= cfg.min_common_views) & (
            agree >= cfg.min_agreement * np.maximum(common, 1)
        )
    return keep


def _merge_pieces(comp_of: np.ndarray, labels: np.ndarray, cfg: AssociationConfig) -> np.ndarray:
    """Merge graph components whose majority masks coincide in most views that see both."""
    valid = comp_of >= 0
    if not valid.any():
        return comp_of
    sizes = np.bincount(comp_of[valid])
    pieces = np.nonzero(sizes >= cfg.min_piece_gaussians)[0]
    if len(pieces) < 2:
        return comp_of
    # small pieces are compared but never bridge two others: only pieces of at least
    # ``min_object_gaussians`` can be merged with each other; a small one joins its best large match
    large = sizes[pieces] >= cfg.min_object_gaussians
    pos = np.full(len(sizes), -1)
    pos[pieces] = np.arange(len(pieces))
    v_count = labels.shape[1]
    modal = np.zeros((len(pieces), v_count), np.int64)  # majority mask of each piece per view (0 = unseen)
    sel = np.nonzero(valid & (pos[np.maximum(comp_of, 0)] >= 0))[0]
    pc = pos[comp_of[sel]]
    for v in range(v_count):
        lab = labels[sel, v]
        ok = lab > 0
        if not ok.any():
            continue
        key = pc[ok] * (int(lab.max()) + 1) + lab[ok]
        uk, cnt = np.unique(key, return_counts=True)
        piece, lb = uk // (int(lab.max()) + 1), uk % (int(lab.max()) + 1)
        best = np.zeros(len(pieces), np.int64)
        best_cnt = np.zeros(len(pieces), np.int64)
        for p_, l_, c_ in zip(piece, lb, cnt, strict=True):
            if c_ > best_cnt[p_]:
                best_cnt[p_], best[p_] = c_, l_
        modal[:, v] = best
    seen = modal > 0
    common = seen.astype(np.int32) @ seen.T.astype(np.int32)  # (P, P) views seeing both
    same = np.zeros_like(common)
    for v in range(v_count):
        m = modal[:, v]
        idx = np.nonzero(m > 0)[0]
        if len(idx) > 1:
            eq = m[idx][:, None] == m[idx][None, :]
            same[np.ix_(idx, idx)] += eq
    parent = np.arange(len(pieces))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return int(x)

    rate = same / np.maximum(common, 1)
    ok = (common >= cfg.merge_min_views) & (rate >= cfg.merge_agreement)
    np.fill_diagonal(ok, False)
    a_idx, b_idx = np.nonzero(np.triu(ok & large[:, None] & large[None, :], 1))
    for a, b in zip(a_idx, b_idx, strict=True):
        parent[find(int(b))] = find(int(a))
    for a in np.nonzero(~large)[0]:  # a small piece joins the large piece it agrees with best
        cand = np.nonzero(ok[a] & large)[0]
        if len(cand):
            parent[find(int(a))] = find(int(cand[np.argmax(rate[a, cand])]))
    root = np.array([find(i) for i in range(len(pieces))])
    out = np.full_like(comp_of, -1)
    keep = valid & (pos[np.maximum(comp_of, 0)] >= 0)
    out[keep] = pieces[root[pos[comp_of[keep]]]]
    return out


def _renumber(comp: np.ndarray, min_size: int) -> tuple[np.ndarray, int]:
    """Component labels (-1 = none) -> ids 1..G by decreasing size, dropping those below ``min_size``."""
    out = np.zeros(len(comp), np.int64)
    if not (comp >= 0).any():
        return out, 0
    sizes = np.bincount(comp[comp >= 0])
    order = [int(c) for c in np.argsort(-sizes, kind="stable") if sizes[c] >= min_size]
    lut = np.zeros(len(sizes), np.int64)
    for i, c in enumerate(order):
        lut[c] = i + 1
    out[comp >= 0] = lut[comp[comp >= 0]]
    return out, len(order)


def _propagate(labels: np.ndarray, gid: np.ndarray, g_count: int, assign: list[dict[int, int]]) -> np.ndarray:
    """Every seen Gaussian without an id takes the id its assigned masks vote for most."""
    votes = np.zeros((len(gid), g_count + 1), np.int32)
    for v, amap in enumerate(assign):
        col = labels[:, v]
        sel = np.nonzero(col > 0)[0]
        if not len(sel):
            continue
        lut = np.zeros(int(col.max()) + 1, np.int64)
        for lb, g_ in amap.items():
            lut[lb] = g_
        np.add.at(votes, (sel, lut[col[sel]]), 1)
    votes[:, 0] = 0
    out = np.where(votes.max(1) > 0, votes.argmax(1), 0)
    out[gid > 0] = gid[gid > 0]
    return out


def _leftover_objects(
    labels: np.ndarray, gid: np.ndarray, g_count: int, cfg: AssociationConfig
) -> tuple[np.ndarray, int]:
    """Open objects for masks whose Gaussians (at least ``leftover_share`` of them) no object owns:
    each joins the new object holding most of its Gaussians (``match_share``), else starts one."""
    gid = gid.copy()
    owner = np.zeros(len(gid), np.int64)
    count: dict[int, int] = {}
    for v in range(labels.shape[1]):
        col = labels[:, v]
        for lb in np.unique(col[col > 0]):
            gs = np.nonzero(col == lb)[0]
            free = gs[gid[gs] == 0]
            if len(free) < cfg.min_mask_gaussians or len(free) < cfg.leftover_share * len(gs):
                continue
            own = owner[free]
            owned = own[own > 0]
            target = 0
            if len(owned) >= cfg.match_share * len(free) * 0.5:
                vals, cnt = np.unique(owned, return_counts=True)
                if cnt.max() >= cfg.match_share * len(owned):
                    target = int(vals[cnt.argmax()])
            if target == 0:
                target = len(count) + 1
                count[target] = 0
            owner[free[owner[free] == 0]] = target
    kept = 0
    for t in count:
        members = np.nonzero(owner == t)[0]
        if len(members) >= cfg.min_object_gaussians:
            kept += 1
            gid[members] = g_count + kept
    return gid, g_count + kept


def _assign_masks(
    labels: np.ndarray, gid: np.ndarray, g_count: int, cfg: AssociationConfig
) -> list[dict[int, int]]:
    """Per view, per mask: the global id owning at least ``match_share`` of the mask's Gaussians that
    have an id (0 when none does, or when too few of them have one)."""
    out: list[dict[int, int]] = []
    for v in range(labels.shape[1]):
        col = labels[:, v]
        assign: dict[int, int] = {}
        sel = np.nonzero(col > 0)[0]
        if len(sel):
            key = col[sel].astype(np.int64) * (g_count + 1) + gid[sel]
            uk, cnt = np.unique(key, return_counts=True)
            lab, obj = uk // (g_count + 1), uk % (g_count + 1)
            for lb in np.unique(lab):
                rows = lab == lb
                owned = obj[rows] > 0
                tot = int(cnt[rows][owned].sum())
                assign[int(lb)] = 0
                if tot >= max(1, cfg.min_mask_gaussians // 2) and tot >= cfg.min_owned_share * int(
                    cnt[rows].sum()
                ):
                    best = int(np.argmax(np.where(owned, cnt[rows], -1)))
                    if cnt[rows][best] >= cfg.match_share * tot:
                        assign[int(lb)] = int(obj[rows][best])
        out.append(assign)
    return out


def associate(
    scene: GaussianScene,
    cameras: Cameras,
    masks: Sequence[np.ndarray],
    *,
    cfg: AssociationConfig = AssociationConfig(),
    backend: str = "auto",
    weights: Sequence | None = None,
    progress: bool = False,
) -> Association:
    """Make per-view mask ids (arbitrary per view) globally consistent through the 3D Gaussians.

    1. Per view, the Gaussians on the visible surface and the mask each lies in (from blend weights
       or rendered depth), giving every Gaussian a label per view (0 = not seen there).
    2. A co-labelling graph: each seen Gaussian is linked to those of its k nearest seen neighbours in
       3D that share its mask in at least ``min_agreement`` of their common views. Masks that the 2D
       segmenter merged or split in a few views do not break this, because the vote is over all views.
    3. Connected components of the graph are the global objects (the id -> Gaussian-set bank); two
       partial objects seen from different sides join as soon as a view sees both in one mask.
    4. Each mask takes the id of the object owning at least ``match_share`` of its Gaussians, else it
       is left out (0), so masks straddling objects never teach the field a wrong id.

    Args:
        scene: the Gaussians (geometry is only read).
        cameras: C views; each is resized to its mask's resolution.
        masks: C id maps (H, W) int, 0 = no mask, ids arbitrary per view.
        weights: optional per-view blend weights at the masks' resolution (``cfg.surface`` 'weights'
            or 'auto' then uses them; otherwise visible surfaces come from rendered depth).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    assert len(masks) == len(cameras), (len(masks), len(cameras))
    use_weights = weights is not None and cfg.surface in ("auto", "weights")
    if cfg.surface == "weights" and weights is None:
        raise ValueError("AssociationConfig.surface='weights' needs the views' blend weights")
    it = range(len(cameras))
    if progress:
        from rich.progress import track

        it = track(it, description="association: visible surfaces")
    n = scene.num_gaussians
    labels = np.zeros((n, len(masks)), np.int32)  # (N, V) per-view mask id under each Gaussian
    for v in it:
        h, w = masks[v].shape
        if use_weights:
            smp = surface_from_weights(weights[v], masks[v], cfg=cfg)
        else:
            smp = surface_samples(scene, cameras[v].resized_to(w, h), masks[v], cfg=cfg, backend=backend)
        labels[smp.gaussians, v] = smp.labels
    # masks with too few visible Gaussians carry no reliable evidence
    for v in range(len(masks)):
        col = labels[:, v]
        ids, cnt = np.unique(col[col > 0], return_counts=True)
        small = ids[cnt < cfg.min_mask_gaussians]
        if len(small):
            col[np.isin(col, small)] = 0

    # only "core" Gaussians, seen in enough views, enter the graph: those seen in few views (grazing
    # surfaces, contact points between objects) carry labels that would chain touching objects together
    n_seen = (labels > 0).sum(1)
    core_min = max(cfg.min_core_views, int(np.ceil(cfg.core_views_share * n_seen.max()))) if n else 0
    seen = np.nonzero(n_seen >= max(core_min, 1))[0]
    comp_of = np.full(n, -1, np.int64)
    if len(seen) > 1:
        pts = scene.means.detach().cpu().numpy()[seen]
        k = min(cfg.graph_k, len(seen) - 1)
        _, nb = cKDTree(pts).query(pts, k=k + 1)
        pairs = np.stack([np.repeat(np.arange(len(seen)), k), nb[:, 1:].reshape(-1)], 1)
        ok = _links(labels[seen], pairs, cfg)
        pairs = pairs[ok]
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(seen), len(seen)))
        _, comp = connected_components(g, directed=False)
        comp_of[seen] = comp
    elif len(seen) == 1:
        comp_of[seen] = 0
    comp_of = _merge_pieces(comp_of, labels, cfg)
    # the bank: components large enough, numbered 1..G by decreasing size
    sizes = np.bincount(comp_of[comp_of >= 0]) if (comp_of >= 0).any() else np.zeros(0, np.int64)
    order = [int(c) for c in np.argsort(-sizes, kind="stable") if sizes[c] >= cfg.min_object_gaussians]
    new_id = np.zeros(len(sizes) + 1, np.int64)  # component -> global id (0 = dropped); index -1 -> 0
    for i, c in enumerate(order):
        new_id[c] = i + 1
    gid = new_id[comp_of]  # (N,) global id per Gaussian, 0 = none (comp_of -1 maps to the last slot)
    gid[comp_of < 0] = 0

    g_count = len(order)
    full = _propagate(labels, gid, g_count, _assign_masks(labels, gid, g_count, cfg))
    # objects too rarely seen to have core Gaussians: a greedy bank over masks that no object owns
    full, g_count = _leftover_objects(labels, full, g_count, cfg)
    # objects that turn out to be the same (their majority masks coincide in most views) are merged
    merged = _merge_pieces(full - 1, labels, cfg)
    full, g_count = _renumber(merged, cfg.min_object_gaussians)
    mask_assignment = _assign_masks(labels, full, g_count, cfg)
    full = _propagate(labels, full, g_count, mask_assignment)
    gaussian_sets = {i + 1: np.nonzero(full == i + 1)[0] for i in range(g_count)}
    id_maps = []
    for v, m in enumerate(masks):
        lut = np.zeros(int(m.max()) + 1 if m.size else 1, np.int32)
        for lb, g_ in mask_assignment[v].items():
            if lb < len(lut):
                lut[lb] = g_
        id_maps.append(lut[m])
    return Association(
        id_maps=id_maps, num_objects=g_count, gaussian_sets=gaussian_sets, mask_assignment=mask_assignment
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
