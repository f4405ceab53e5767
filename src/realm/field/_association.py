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
from realm.render._projection import project_points as _project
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
    """Pinhole projection of (N, 3) world points: returns uv (C, N, 2) pixels and z (C, N) (the
    renderer's :func:`realm.render._projection.project_points` with the cameras' own tensors)."""
    dev = means.device
    return _project(means, cameras.viewmats(dev).to(means.dtype), cameras.Ks(dev).to(means.dtype))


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


def typical_mass(total: torch.Tensor) -> float:
    """The mass-weighted median of the (N,) per-Gaussian blend weights of a view (pixel units): the
    weight of the Gaussians that carry half of the view's weight. It scales as 1 / density (Gaussians
    ten times as many and as small carry a tenth each) and ignores the many faint contributors."""
    t = total[total > 0]
    if not len(t):
        return 0.0
    t = torch.sort(t).values
    c = torch.cumsum(t, 0)
    return float(t[int(torch.searchsorted(c, 0.5 * c[-1]))])


def weight_floor(total: torch.Tensor, cfg: AssociationConfig) -> float:
    """The least blend weight (pixel units) a Gaussian must carry in a mask, for a view whose (N,)
    per-Gaussian total weights are ``total``: ``min_weight_mass``, or with ``density_relative``
    ``min_weight_fraction`` of the view's :func:`typical_mass`."""
    if cfg.density_relative:
        return cfg.min_weight_fraction * typical_mass(total)
    return cfg.min_weight_mass


def surface_from_weights(
    weights, mask_ids: np.ndarray, *, cfg: AssociationConfig = AssociationConfig()
) -> SurfaceSample:
    """The Gaussians of one view that put most of their blend weight into one mask.

    ``weights``: the view's :class:`realm.render._weights.BlendWeights` (same size as ``mask_ids``).
    A Gaussian gets the mask that holds at least ``weight_share`` of its weight in the view, provided
    that is at least :func:`weight_floor`; other Gaussians are not on the visible surface.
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
    ok = (mass >= weight_floor(total, cfg)) & (mass >= cfg.weight_share * total[g])
    return SurfaceSample(gaussians=g[ok].cpu().numpy(), labels=(uk[ok] % lmax).cpu().numpy().astype(np.int32))


def surface_from_render(
    scene: GaussianScene,
    camera: Cameras,
    mask_ids: np.ndarray,
    *,
    cfg: AssociationConfig = AssociationConfig(),
    backend: str = "auto",
    max_channels: int = 64,
) -> SurfaceSample:
    """:func:`surface_from_weights` without precomputed weights, through any render backend.

    Renders zero features (N, K) with one channel per mask (plus one for unmasked pixels) and
    back-propagates the masks' one-hot maps: the gradient of feature (i, k) is Gaussian i's total
    blend weight inside mask k. Masks are processed ``max_channels`` at a time.
    """
    from realm.render import render

    assert len(camera) == 1, len(camera)
    h, w = mask_ids.shape
    assert (int(camera.width[0]), int(camera.height[0])) == (w, h), (
        camera.width,
        camera.height,
        mask_ids.shape,
    )
    dev = scene.device
    n = scene.num_gaussians
    m = torch.as_tensor(mask_ids.astype(np.int64), device=dev)
    labels_in_view = torch.unique(m)
    mass_best = torch.zeros(n, device=dev)
    label_best = torch.zeros(n, dtype=torch.int64, device=dev)
    total = torch.zeros(n, device=dev)
    geo = scene.detached()
    for s0 in range(0, len(labels_in_view), max_channels):
        chunk = labels_in_view[s0 : s0 + max_channels]
        feats = torch.zeros(n, len(chunk), device=dev, requires_grad=True)
        with torch.enable_grad():
            out = render(geo, camera, features=feats, rgb=False, depth="none", backend=backend)
            onehot = (m[..., None] == chunk).to(out.features.dtype)  # (H, W, K)
            (out.features[0] * onehot).sum().backward()
        g = feats.grad  # (N, K) blend-weight mass of each Gaussian per mask
        total += g.sum(1)
        g = torch.where((chunk > 0)[None], g, torch.zeros_like(g))  # label 0 = no mask: never a label
        gm, gi = g.max(1)
        better = gm > mass_best
        mass_best = torch.where(better, gm, mass_best)
        label_best = torch.where(better, chunk[gi], label_best)
    floor = weight_floor(total, cfg)
    ok = (label_best > 0) & (mass_best >= floor) & (mass_best >= cfg.weight_share * total)
    idx = torch.nonzero(ok).squeeze(1)
    return SurfaceSample(gaussians=idx.cpu().numpy(), labels=label_best[idx].cpu().numpy().astype(np.int32))


@dataclass(frozen=True)
class Counts:
    """The association's size thresholds as Gaussian counts: the ``AssociationConfig`` ``*_gaussians``
    counts, or with ``density_relative`` its areas (in mask pixels' worth) times :attr:`unit`, the
    scene's measured density."""

    unit: float
    """Density unit: the median over views of visible (labelled) Gaussians per mask pixel (NaN when the
    counts are absolute)."""
    mask: int
    """``min_mask_area`` in Gaussians."""
    modal_min: int
    """``modal_min_area`` in Gaussians."""
    modal_view: int
    """``modal_view_area`` in Gaussians."""
    piece: int
    """``min_piece_area`` in Gaussians."""
    object: int
    """``min_object_area`` in Gaussians."""
    core_views: int
    """``min_core_views`` at this density."""
    common_views: int
    """``min_common_views`` at this density."""

    @staticmethod
    def measure(labels: np.ndarray, masks: Sequence[np.ndarray], cfg: AssociationConfig) -> Counts:
        """The counts for (N, V) per-view labels of Gaussians and the V masks they come from."""
        if not cfg.density_relative:
            return Counts(
                float("nan"),
                cfg.min_mask_gaussians,
                cfg.modal_min_gaussians,
                cfg.modal_view_gaussians,
                cfg.min_piece_gaussians,
                cfg.min_object_gaussians,
                cfg.min_core_views,
                cfg.min_common_views,
            )
        per_view = []
        for v, m in enumerate(masks):
            px = int((m > 0).sum())
            if px:
                per_view.append(int((labels[:, v] > 0).sum()) / px)
        unit = float(np.median(per_view)) if per_view else 0.0

        def count(area: float) -> int:
            return max(1, int(round(area * unit)))

        scale = 1.0
        if cfg.view_unit > 0 and unit > cfg.view_unit:
            scale = (cfg.view_unit / unit) ** cfg.view_exponent

        return Counts(
            unit,
            count(cfg.min_mask_area),
            count(cfg.modal_min_area),
            count(cfg.modal_view_area),
            count(cfg.min_piece_area),
            count(cfg.min_object_area),
            max(1, int(round(cfg.min_core_views * scale))),
            max(1, int(round(cfg.min_common_views * scale))),
        )


def _roots(parent: np.ndarray) -> np.ndarray:
    while True:
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            return parent
        parent = nxt


def _modal_masks(labels: np.ndarray, min_count: int) -> np.ndarray:
    """(V,) the majority mask of a cluster's (M, V) labels per view, 0 where fewer than ``min_count``
    of its Gaussians are labelled."""
    out = np.zeros(labels.shape[1], np.int64)
    for v in range(labels.shape[1]):
        c = labels[:, v]
        c = c[c > 0]
        if len(c) >= min_count:
            out[v] = np.bincount(c).argmax()
    return out


def _linkage(labels: np.ndarray, pts: np.ndarray, cfg: AssociationConfig, counts: Counts) -> np.ndarray:
    """Cluster Gaussians (labels (M, V), positions (M, 3)) by average linkage over a kNN graph.

    Edge (i, j) carries how often i and j lie in the same mask over their common views. In rounds,
    each cluster joins the neighbouring cluster whose edges to it agree most on average (at least
    ``link_agreement``; one join per cluster per round). With ``density_relative``, pairs farther apart
    than ``link_radius`` times the local spacing of the denser end are no edges (an isolated floater stays alone). Two clusters of
    ``counts.modal_min`` or more
    join only if their majority masks also coincide in at least ``merge_agreement`` of the views seeing
    both, so that a thin band of ambiguous contact Gaussians cannot chain two objects together.
    Returns (M,) cluster labels.
    """
    from scipy.spatial import cKDTree

    m = len(pts)
    if m < 2:
        return np.zeros(m, np.int64)
    k = min(cfg.graph_k, m - 1)
    dist, nb = cKDTree(pts).query(pts, k=k + 1)
    i = np.repeat(np.arange(m), k)
    j = nb[:, 1:].reshape(-1)
    if cfg.density_relative:
        spacing = dist[:, k]
        near = dist[:, 1:].reshape(-1) <= cfg.link_radius * np.minimum(spacing[i], spacing[j])
        i, j = i[near], j[near]
    common = np.zeros(len(i), np.int32)
    agree = np.zeros(len(i), np.int32)
    chunk = 1 << 18
    for s0 in range(0, len(i), chunk):
        li, lj = labels[i[s0 : s0 + chunk]], labels[j[s0 : s0 + chunk]]
        both = (li > 0) & (lj > 0)
        common[s0 : s0 + chunk] = both.sum(1)
        agree[s0 : s0 + chunk] = ((li == lj) & both).sum(1)
    keep = common >= counts.common_views
    i, j = i[keep], j[keep]
    w, s = common[keep].astype(np.float64), agree[keep].astype(np.float64)
    parent = np.arange(m)
    while True:
        r = parent.copy()
        a, b = r[i], r[j]
        cross = a != b
        if not cross.any():
            break
        lo, hi = np.minimum(a[cross], b[cross]), np.maximum(a[cross], b[cross])
        uk, inv = np.unique(lo.astype(np.int64) * m + hi, return_inverse=True)
        mean = np.bincount(inv, s[cross]) / np.bincount(inv, w[cross])
        cand = np.nonzero(mean >= cfg.link_agreement)[0]
        if not len(cand):
            break
        cand = cand[np.argsort(-mean[cand], kind="stable")]
        size = np.bincount(r, minlength=m)
        by_root = np.argsort(r, kind="stable")
        start = np.concatenate([[0], np.cumsum(size)])
        used: set[int] = set()
        modal: dict[int, np.ndarray] = {}
        joined = 0
        for e in cand:
            x, y = int(uk[e] // m), int(uk[e] % m)
            if x in used or y in used:
                continue
            if size[x] >= counts.modal_min and size[y] >= counts.modal_min:
                for z in (x, y):
                    if z not in modal:
                        members = by_root[start[z] : start[z + 1]]
                        modal[z] = _modal_masks(labels[members], counts.modal_view)
                mx, my = modal[x], modal[y]
                both = (mx > 0) & (my > 0)
                if both.sum() >= cfg.merge_min_views and (mx[both] == my[both]).mean() < cfg.merge_agreement:
                    continue
            used.update((x, y))
            parent[y] = x
            joined += 1
        if not joined:
            break
        parent = _roots(parent)
    return parent


def _group_modal(group: np.ndarray, labels: np.ndarray, n_groups: int, min_count: int) -> np.ndarray:
    """(G, V) majority mask of each group per view (0 where fewer than ``min_count`` of its Gaussians
    are labelled there); ``group`` (M,) in 0..G-1 for the Gaussians whose (M, V) ``labels`` are given."""
    v_count = labels.shape[1]
    modal = np.zeros((n_groups, v_count), np.int64)
    for v in range(v_count):
        lab = labels[:, v]
        ok = lab > 0
        if not ok.any():
            continue
        top = int(lab.max()) + 1
        uk, cnt = np.unique(group[ok].astype(np.int64) * top + lab[ok], return_counts=True)
        g_, l_ = uk // top, uk % top
        order = np.lexsort((-cnt, g_))  # per group, the most frequent label first
        first = np.ones(len(order), bool)
        first[1:] = g_[order][1:] != g_[order][:-1]
        best = order[first]
        keep = cnt[best] >= min_count
        modal[g_[best][keep], v] = l_[best][keep]
    return modal


def _agreement(modal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G, G) views seeing both groups, and the share of those where their majority masks coincide."""
    seen = modal > 0
    common = seen.astype(np.int32) @ seen.T.astype(np.int32)
    same = np.zeros_like(common)
    for v in range(modal.shape[1]):
        idx = np.nonzero(seen[:, v])[0]
        if len(idx) > 1:
            m = modal[idx, v]
            same[np.ix_(idx, idx)] += m[:, None] == m[None, :]
    return common, same / np.maximum(common, 1)


def _merge_pieces(
    comp_of: np.ndarray, labels: np.ndarray, cfg: AssociationConfig, counts: Counts
) -> np.ndarray:
    """Merge pieces (components, or objects) that are one object: their majority masks coincide in at
    least ``merge_agreement`` of the views seeing both (at least ``merge_min_views``).

    Agglomerative: in rounds, each group joins its best-agreeing partner, and the majority masks are
    recomputed for the merged groups before the next round, so a piece that agrees with two different
    objects cannot bridge them. Pieces under ``counts.object`` never take part in that; each
    joins the final group it agrees with best. Pieces under ``counts.piece`` are dropped.
    """
    valid = comp_of >= 0
    if not valid.any():
        return comp_of
    sizes = np.bincount(comp_of[valid])
    pieces = np.nonzero(sizes >= counts.piece)[0]
    out = np.full_like(comp_of, -1)
    if len(pieces) == 0:
        return out
    pos = np.full(len(sizes), -1)
    pos[pieces] = np.arange(len(pieces))
    sel = np.nonzero(valid)[0]
    sel = sel[pos[comp_of[sel]] >= 0]
    pc = pos[comp_of[sel]]  # piece index per selected Gaussian
    lab = labels[sel]
    large = sizes[pieces] >= counts.object
    group = np.arange(len(pieces))  # piece -> group (a large piece's index)
    while True:
        live = np.nonzero(large & (group == np.arange(len(pieces))))[0]
        if len(live) < 2:
            break
        gpos = np.full(len(pieces), -1)
        gpos[live] = np.arange(len(live))
        member = gpos[group[pc]]
        inl = member >= 0
        modal = _group_modal(member[inl], lab[inl], len(live), counts.modal_view)
        common, rate = _agreement(modal)
        ok = (common >= cfg.merge_min_views) & (rate >= cfg.merge_agreement)
        np.fill_diagonal(ok, False)
        a_idx, b_idx = np.nonzero(np.triu(ok, 1))
        if not len(a_idx):
            break
        order = np.argsort(-rate[a_idx, b_idx], kind="stable")
        used: set[int] = set()
        for e in order:
            a, b = int(a_idx[e]), int(b_idx[e])
            if a in used or b in used:
                continue
            used.update((a, b))
            ga, gb = live[a], live[b]
            group[group == gb] = ga
    # small pieces join the group they agree with best (never bridging two)
    small = np.nonzero(~large)[0]
    roots = np.nonzero(large & (group == np.arange(len(pieces))))[0]
    if len(small) and len(roots):
        both = np.concatenate([roots, small])
        gpos = np.full(len(pieces), -1)
        gpos[roots] = np.arange(len(roots))
        gpos[small] = len(roots) + np.arange(len(small))
        key = np.where(large[pc], gpos[group[pc]], gpos[pc])
        modal = _group_modal(key, lab, len(both), counts.modal_view)
        common, rate = _agreement(modal)
        for si, p in enumerate(small):
            row = len(roots) + si
            cand = np.nonzero(
                (common[row, : len(roots)] >= cfg.merge_min_views)
                & (rate[row, : len(roots)] >= cfg.merge_agreement)
            )[0]
            if len(cand):
                group[p] = roots[cand[np.argmax(rate[row, cand])]]
    out[sel] = pieces[group[pc]]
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


def _propagate(
    labels: np.ndarray,
    gid: np.ndarray,
    g_count: int,
    assign: list[dict[int, int]],
    cfg: AssociationConfig,
    pts: np.ndarray,
    spacing: np.ndarray | None = None,
) -> np.ndarray:
    """Every seen Gaussian without an id takes the id its assigned masks vote for most, provided those
    masks hold it in at least ``propagate_share`` of the views that label it, and (``density_relative``)
    a Gaussian of that id lies within ``link_radius`` times its spacing among the id-holding Gaussians
    and at most the id's median (N,) scene ``spacing`` (labelled by its neighbours: a floater in front
    of an object, which the object's masks cover in every view, stays unlabelled, and passes no id on
    to the floaters near it)."""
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
    seen = votes.sum(1)
    votes[:, 0] = 0
    best = votes.max(1)
    out = np.where((best > 0) & (best >= cfg.propagate_share * seen), votes.argmax(1), 0)
    out[gid > 0] = gid[gid > 0]
    if not cfg.density_relative or spacing is None:
        return out
    # grown from the Gaussians that have an id, ring by ring (``propagate_rounds`` at most)
    want = out.copy()
    out = gid.copy()
    typical = np.full(g_count + 1, np.inf)  # per id: the median spacing of the Gaussians it starts with
    for k in np.unique(gid[gid > 0]):
        typical[k] = np.median(spacing[gid == k])
    for _ in range(cfg.propagate_rounds):
        cand = np.nonzero((want > 0) & (out == 0))[0]
        ok = _near_own_id(pts, typical, out, cand, want[cand], cfg)
        if not ok.any():
            break
        out[cand[ok]] = want[cand[ok]]
    return out


def neighbourhood(pts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each point's ``k`` nearest other points: (M, k) distances and indices, ascending (fewer columns
    when there are fewer points). Column -1 is the point's spacing in the scene's own units: small on a
    surface, large for a floater in free space."""
    from scipy.spatial import cKDTree

    k = min(k, len(pts) - 1)
    if k < 1:
        return np.zeros((len(pts), 0)), np.zeros((len(pts), 0), np.int64)
    dist, nb = cKDTree(pts).query(pts, k=k + 1)
    return dist[:, 1:], nb[:, 1:]


def fill_labels(
    labels: np.ndarray, dist: np.ndarray, nb: np.ndarray, cfg: AssociationConfig, *, chunk: int = 1 << 15
) -> np.ndarray:
    """(N, V) per-view labels where each Gaussian a view leaves unlabelled takes the label that most of
    its nearest neighbours (``dist``, ``nb``: (N, k) from :func:`neighbourhood`) within ``link_radius``
    times the denser end's spacing carry in that view, when at least ``fill_votes`` of them do (ties:
    the nearer neighbour's). Only the view's own labels vote (one pass, no chains)."""
    out = labels.copy()
    k = nb.shape[1]
    if cfg.fill_votes < 1 or k == 0:
        return out
    spacing = dist[:, -1]
    for s0 in range(0, len(labels), chunk):
        sl = slice(s0, s0 + chunk)
        near = dist[sl] <= cfg.link_radius * np.minimum(spacing[sl, None], spacing[nb[sl]])  # (B, k)
        lab = labels[nb[sl]] * near[..., None]  # (B, k, V) neighbour labels, 0 = none or too far
        votes = np.zeros(lab.shape, np.int16)
        for j in range(k):
            votes[:, j] = ((lab == lab[:, j : j + 1]) & (lab[:, j : j + 1] > 0)).sum(1)
        best = votes.argmax(1)  # (B, V) first (nearest) neighbour with the most votes
        top = np.take_along_axis(votes, best[:, None], 1)[:, 0]
        pick = np.take_along_axis(lab, best[:, None], 1)[:, 0]
        own = out[sl]
        own[:] = np.where((own == 0) & (top >= cfg.fill_votes), pick, own)
    return out


def _near_own_id(
    pts: np.ndarray,
    typical: np.ndarray,
    gid: np.ndarray,
    cand: np.ndarray,
    want: np.ndarray,
    cfg: AssociationConfig,
) -> np.ndarray:
    """(len(cand),) bool: Gaussian ``cand[i]`` has a Gaussian of id ``want[i]`` (by ``gid``) among its
    ``graph_k`` nearest id-holding Gaussians, within ``link_radius`` times the lesser of that Gaussian's
    spacing among the id-holding ones and the id's ``typical`` (G + 1,) spacing in the scene (the median
    of its Gaussians' spacings): a chain of floaters, each far from the next, never carries an
    id from a sparse edge of a surface into free space."""
    from scipy.spatial import cKDTree

    anchors = np.nonzero(gid > 0)[0]
    if not len(cand) or len(anchors) < 2:
        return np.zeros(len(cand), bool)
    k = min(cfg.graph_k, len(anchors) - 1)
    tree = cKDTree(pts[anchors])
    among = tree.query(pts[anchors], k=k + 1)[0][:, k]  # each anchor's spacing among the anchors
    d, nb = tree.query(pts[cand], k=k)
    d, nb = d.reshape(len(cand), k), nb.reshape(len(cand), k)
    reach = np.minimum(among[nb], typical[want][:, None])
    return ((gid[anchors[nb]] == want[:, None]) & (d <= cfg.link_radius * reach)).any(1)


def _leftover_objects(
    labels: np.ndarray, gid: np.ndarray, g_count: int, cfg: AssociationConfig, counts: Counts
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
            if len(free) < counts.mask or len(free) < cfg.leftover_share * len(gs):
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
        if len(members) >= counts.object:
            kept += 1
            gid[members] = g_count + kept
    return gid, g_count + kept


def _assign_masks(
    labels: np.ndarray, gid: np.ndarray, g_count: int, cfg: AssociationConfig, counts: Counts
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
                if tot >= max(1, counts.mask // 2) and tot >= cfg.min_owned_share * int(cnt[rows].sum()):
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

    1. Per view, the Gaussians on the visible surface and the mask each lies in (the mask holding most
       of a Gaussian's blend weight, or rendered depth), giving every Gaussian a label per view.
    2. Gaussians seen in at least ``min_core_views`` views are clustered by average linkage over a 3D
       k-nearest-neighbour graph whose edges say how often two neighbours share a mask
       (:func:`_linkage`); two large clusters join only if their majority masks agree too, so masks
       that the 2D segmenter merged in a few views, or contact bands, do not chain objects.
    3. Pieces whose majority masks coincide in most views seeing both are merged agglomeratively
       (:func:`_merge_pieces`): the id -> Gaussian-set bank.
    4. The other seen Gaussians take the id of the masks holding them in most of their views
       (``propagate_share``); masks that no object owns open new objects; objects found twice merge.
    5. Each mask takes the id of the object owning at least ``match_share`` of its Gaussians, else it
       is left out (0), so masks straddling objects never teach the field a wrong id.

    Args:
        scene: the Gaussians (geometry is only read).
        cameras: C views; each is resized to its mask's resolution.
        masks: C id maps (H, W) int, 0 = no mask, ids arbitrary per view.
        weights: optional per-view blend weights at the masks' resolution (``cfg.surface`` 'weights'
            or 'auto' then uses them; otherwise visible surfaces come from rendered depth).
    """
    assert len(masks) == len(cameras), (len(masks), len(cameras))
    it = range(len(cameras))
    if progress:
        from realm._progress import track

        it = track(it, description="association: visible surfaces")
    n = scene.num_gaussians
    labels = np.zeros((n, len(masks)), np.int32)  # (N, V) per-view mask id under each Gaussian
    for v in it:
        h, w = masks[v].shape
        if cfg.surface == "depth":
            smp = surface_samples(scene, cameras[v].resized_to(w, h), masks[v], cfg=cfg, backend=backend)
        elif weights is not None:
            smp = surface_from_weights(weights[v], masks[v], cfg=cfg)
        else:
            smp = surface_from_render(scene, cameras[v].resized_to(w, h), masks[v], cfg=cfg, backend=backend)
        labels[smp.gaussians, v] = smp.labels
    pts = scene.means.detach().cpu().numpy()
    spacing = None
    if cfg.density_relative:
        dist, nb = neighbourhood(pts, cfg.graph_k)
        spacing = dist[:, -1] if dist.shape[1] else np.zeros(n)
        labels = fill_labels(labels, dist, nb, cfg)
    # every count threshold in Gaussians at this scene's density
    counts = Counts.measure(labels, masks, cfg)
    # masks with too few visible Gaussians carry no reliable evidence
    for v in range(len(masks)):
        col = labels[:, v]
        ids, cnt = np.unique(col[col > 0], return_counts=True)
        small = ids[cnt < counts.mask]
        if len(small):
            col[np.isin(col, small)] = 0

    # only "core" Gaussians, seen in enough views, enter the graph; the others get ids afterwards
    n_seen = (labels > 0).sum(1)
    seen = np.nonzero(n_seen >= max(counts.core_views, 1))[0]
    comp_of = np.full(n, -1, np.int64)
    if len(seen):
        comp_of[seen] = _linkage(labels[seen], pts[seen], cfg, counts)
    comp_of = _merge_pieces(comp_of, labels, cfg, counts)
    # the bank: components large enough, numbered 1..G by decreasing size
    sizes = np.bincount(comp_of[comp_of >= 0]) if (comp_of >= 0).any() else np.zeros(0, np.int64)
    order = [int(c) for c in np.argsort(-sizes, kind="stable") if sizes[c] >= counts.object]
    new_id = np.zeros(len(sizes) + 1, np.int64)  # component -> global id (0 = dropped); index -1 -> 0
    for i, c in enumerate(order):
        new_id[c] = i + 1
    gid = new_id[comp_of]  # (N,) global id per Gaussian, 0 = none (comp_of -1 maps to the last slot)
    gid[comp_of < 0] = 0

    g_count = len(order)
    full = _propagate(
        labels, gid, g_count, _assign_masks(labels, gid, g_count, cfg, counts), cfg, pts, spacing
    )
    # objects too rarely seen to have core Gaussians: a greedy bank over masks that no object owns
    full, g_count = _leftover_objects(labels, full, g_count, cfg, counts)
    # objects that turn out to be the same (their majority masks coincide in most views) are merged
    merged = _merge_pieces(full - 1, labels, cfg, counts)
    full, g_count = _renumber(merged, counts.object)
    mask_assignment = _assign_masks(labels, full, g_count, cfg, counts)
    full = _propagate(labels, full, g_count, mask_assignment, cfg, pts, spacing)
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
