"""Lifting 2D instance masks onto the 3D Gaussians by blend weight: how ``realm field build`` makes the
identity field (``realm.field._build``), with no training.

Every quantity here is a sum of compositing weights ``w = alpha * T`` (in pixel units): what a Gaussian
really contributes to a view's pixels. A Gaussian ten times smaller, or ten times fainter, carries a
tenth of the weight and so a tenth of the say, which makes the lifting density- and opacity-invariant by
construction (FlashSplat's alpha-T assignment, Trace3D's weight-based labels).

1. **Evidence** (:func:`view_evidence`, one render and one backward pass per view, streamed): for each
   view ``v`` and each of its masks ``A``, ``E[g, A]`` = Gaussian ``g``'s blend weight summed over the
   pixels of ``A``; ``U[g, v]`` = its weight on pixels no mask covers.
2. **Matching masks across views** (:func:`mask_affinity`, :func:`cluster_masks`): of the weight that mask
   ``A`` (view ``v``) puts on Gaussians that view ``w`` also sees, the share that falls inside mask ``B``
   of ``w`` is ``C(A -> B) = sum_g E[g, A] E[g, B] / sum_g E[g, A] S_w[g]`` (``S_w`` = all of ``g``'s
   weight in ``w``); the pair's affinity is ``min(C(A -> B), C(B -> A))``. A merged mask (two objects in
   one) or half of a split one reaches about 0.5 with either part and links to neither. Masks are
   clustered by average linkage over the pairs whose views see each other's Gaussians, and two masks of
   one view never share a cluster. A cluster is a candidate object.
3. **Labels** (:func:`vote_labels`): a Gaussian's vote for object ``k`` is its blend weight inside the
   masks of ``k`` over all views; its weight on unmasked pixels votes for "no object". It takes the
   object holding at least ``label_share`` of its votes; a Gaussian whose weight is split between labels
   (a contact band, a huge faint Gaussian over several objects, a floater that lands on another surface
   in every view) is *ambiguous* and belongs to no object: it never drags a surface into an object.
   Objects come from masks only, so a floater or a Gaussian no view sees well never opens one. A mask
   of one object that covers another (:func:`merged_masks`) votes for nothing, and a Gaussian no view
   sees at all takes its neighbours' label (:func:`fill_unseen`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from realm.field._config import LiftConfig
from realm.scene import Cameras, GaussianScene


@dataclass(frozen=True)
class ViewEvidence:
    """One view's blend weights per mask, for every Gaussian."""

    masks: np.ndarray
    """(L,) the view's mask ids (> 0), the columns of ``mass``."""
    mass: sp.csr_matrix
    """(N, L) Gaussian ``g``'s blend weight summed over the pixels of mask ``masks[l]``."""
    unmasked: np.ndarray
    """(N,) float32 its weight on pixels that no mask covers."""


@torch.no_grad()
def view_evidence(
    scene: GaussianScene,
    camera: Cameras,
    mask_ids: np.ndarray,
    *,
    backend: str = "auto",
    max_channels: int = 64,
) -> ViewEvidence:
    """The blend weight of every Gaussian inside every mask of one view, in one render pass.

    Renders zero features with one channel per mask (plus one for unmasked pixels) and back-propagates
    the masks' one-hot maps: the gradient of feature ``(g, l)`` is ``sum_{p in mask l} w_g(p)``
    exactly, on any backend. ``camera`` must have the size of ``mask_ids``.
    """
    from realm.render import render

    assert len(camera) == 1, len(camera)
    h, w = mask_ids.shape
    assert (int(camera.width[0]), int(camera.height[0])) == (w, h), (camera.width, camera.height, (h, w))
    dev = scene.device
    n = scene.num_gaussians
    m = torch.as_tensor(mask_ids.astype(np.int64), device=dev)
    present = torch.unique(m)
    geo = scene.detached()
    cols: list[torch.Tensor] = []
    for s0 in range(0, len(present), max_channels):
        chunk = present[s0 : s0 + max_channels]
        feats = torch.zeros(n, len(chunk), device=dev, requires_grad=True)
        with torch.enable_grad():
            out = render(geo, camera, features=feats, rgb=False, depth="none", backend=backend)
            assert out.features is not None
            onehot = (m[..., None] == chunk).to(out.features.dtype)  # (H, W, K)
            (out.features[0] * onehot).sum().backward()
        assert feats.grad is not None
        cols.append(feats.grad.clamp_min(0))
    g = torch.cat(cols, 1).cpu().numpy()  # (N, K) columns in the order of ``present``
    ids = present.cpu().numpy()
    has0 = bool(len(ids)) and ids[0] == 0
    unmasked = g[:, 0].astype(np.float32) if has0 else np.zeros(n, np.float32)
    body = g[:, 1:] if has0 else g
    return ViewEvidence(
        masks=ids[1:] if has0 else ids,
        mass=sp.csr_matrix(np.where(body > 0, body, 0).astype(np.float32)),
        unmasked=unmasked,
    )


@dataclass(frozen=True)
class Evidence:
    """Every view's :class:`ViewEvidence`, stacked: one column per mask of every view."""

    mass: sp.csc_matrix
    """(N, M) blend weight of Gaussian ``g`` inside mask ``j`` (all views' masks side by side)."""
    view: np.ndarray
    """(M,) int64 the view of mask ``j``."""
    local_id: np.ndarray
    """(M,) int64 its id in that view's mask map."""
    seen: sp.csc_matrix
    """(N, V) Gaussian ``g``'s whole blend weight in view ``v`` (masked or not)."""
    unmasked: np.ndarray
    """(N,) its weight on unmasked pixels, summed over the views."""

    @property
    def num_views(self) -> int:
        return int(self.seen.shape[1])

    @staticmethod
    def stack(views: Sequence[ViewEvidence]) -> Evidence:
        n = views[0].mass.shape[0] if views else 0
        mass = sp.hstack([v.mass for v in views], format="csc") if views else sp.csc_matrix((n, 0))
        none = np.zeros(0, np.int64)
        view = np.concatenate([none] + [np.full(len(v.masks), i, np.int64) for i, v in enumerate(views)])
        local = np.concatenate([none] + [v.masks.astype(np.int64) for v in views])
        seen = sp.hstack(
            [sp.csc_matrix((np.asarray(v.mass.sum(1)).ravel() + v.unmasked)[:, None]) for v in views],
            format="csc",
        )
        unmasked = np.sum([v.unmasked for v in views], axis=0) if views else np.zeros(n)
        return Evidence(
            mass=mass.astype(np.float64),
            view=view.astype(np.int64),
            local_id=local.astype(np.int64),
            seen=seen.astype(np.float64),
            unmasked=np.asarray(unmasked, np.float64),
        )


def _sq(x: sp.csr_matrix, own_view: np.ndarray, e_coo: sp.coo_matrix) -> sp.csr_matrix:
    """(M, N) ``q_A[g]^2 sqrt(S_v[g])`` from ``x`` = ``q_A[g] sqrt(S_v[g])`` (same sparsity)."""
    q = e_coo.data / np.maximum(own_view, 1e-12)
    return sp.csr_matrix((q * q * np.sqrt(np.maximum(own_view, 0)), (e_coo.col, e_coo.row)), shape=x.T.shape)


def _cosine(num: np.ndarray, sq_side, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Cosine of membership vectors: ``num[a, b] / sqrt(n_a(b) n_b(a))``, where ``n_a(b)`` =
    ``sq_side[a, cols[b]]`` is ``a``'s squared norm over the Gaussians that ``b``'s view sees."""
    side = np.asarray(sq_side.toarray() if sp.issparse(sq_side) else sq_side)
    na = side[:, cols]  # (M, M): a's norm in b's view
    nb = side[:, rows].T  # b's norm in a's view
    return num / np.sqrt(np.maximum(na * nb, 1e-24))


def mask_affinity(ev: Evidence, cfg: LiftConfig) -> tuple[np.ndarray, np.ndarray]:
    """(M, M) affinity of every pair of masks, and (M, M) bool: the pair is informative.

    A Gaussian's membership in mask ``A`` of view ``v`` is the share of its weight in ``v`` that falls
    inside ``A``, ``q_A[g] = E[g, A] / S_v[g]``. The affinity of ``A`` and ``B`` (view ``w``) is the soft
    Jaccard index of the two memberships over the Gaussians both views see, each weighing
    ``sqrt(S_v[g] S_w[g])``: ``sum q_A q_B / sum (q_A + q_B - q_A q_B)``. A small object's mask, whose
    boundary error puts a ring of the table around it, scores against the whole table's visible
    Gaussians (nearly 0) and against the same object's other masks by their overlap; a mask two objects
    merged into scores against either by that one's share of it. Every sum is a sparse product.

    Informative: each mask puts at least ``cfg.overlap_share`` of its weight on Gaussians the other's
    view sees (at ``cfg.seen_share`` of their best view's weight or more)."""
    e = ev.mass.tocsr()
    s = ev.seen.tocsr()
    m = e.shape[1]
    if m == 0:
        return np.zeros((0, 0)), np.zeros((0, 0), bool)
    va = ev.view
    root_s = s.sqrt()  # (N, V) sqrt(S_v[g])
    e_coo = e.tocoo()
    own_view = np.asarray(s[e_coo.row, va[e_coo.col]]).ravel()
    core = e_coo.data >= cfg.core_share * own_view  # memberships of a Gaussian mostly inside the mask
    e_coo = sp.coo_matrix((e_coo.data[core], (e_coo.row[core], e_coo.col[core])), shape=e.shape)
    own_view = own_view[core]
    x = sp.csr_matrix(
        (e_coo.data / np.sqrt(np.maximum(own_view, 1e-12)), (e_coo.row, e_coo.col)), shape=e.shape
    )  # (N, M) q_A[g] sqrt(S_v[g])
    num = (x.T @ x).toarray()  # (M, M)
    aff = _cosine(num, _sq(x, own_view, e_coo) @ root_s, va, va)
    seen_by = _seen_by(e, s, s, cfg)  # (M, V)
    informative = (seen_by[:, va] >= cfg.overlap_share) & (seen_by[:, va].T >= cfg.overlap_share)
    informative &= va[:, None] != va[None, :]
    return aff, informative


def _seen_by(mass: sp.spmatrix, seen: sp.spmatrix, cols: sp.spmatrix, cfg: LiftConfig) -> np.ndarray:
    """(M, C) share of each column of ``mass`` (N, M) that lies on Gaussians seen by column ``c`` of
    ``cols`` (N, C): where their weight there is at least ``cfg.seen_share`` of their weight in their
    best view of ``seen`` (N, V)."""
    best = np.asarray(seen.max(1).toarray()).ravel()  # (N,)
    c = sp.coo_matrix(cols)
    keep = c.data >= cfg.seen_share * best[c.row]
    vis = sp.csr_matrix((np.ones(int(keep.sum())), (c.row[keep], c.col[keep])), shape=c.shape)
    own = np.asarray(mass.sum(0)).ravel()
    return (mass.T @ vis).toarray() / np.maximum(own, 1e-12)[:, None]


def cluster_masks(aff: np.ndarray, informative: np.ndarray, view: np.ndarray, cfg: LiftConfig) -> np.ndarray:
    """(M,) cluster of each mask: average linkage over the informative pairs (an informative pair with
    no common Gaussian counts as affinity 0), joining the mutually closest clusters in rounds while
    their average affinity is at least ``cfg.link_affinity`` over at least ``cfg.link_support`` times
    the smaller cluster's size in compared pairs (a single mask that two objects were merged into
    cannot join them); two clusters holding masks of one view are never joined."""
    m = len(aff)
    comp = np.arange(m)
    if m == 0:
        return comp
    nv = int(view.max()) + 1
    sums = np.where(informative, aff, 0.0)
    cnts = informative.astype(np.float64)
    views = np.zeros((m, nv), np.float64)
    views[np.arange(m), view] = 1.0
    alive = np.ones(m, bool)
    while True:
        with np.errstate(invalid="ignore", divide="ignore"):
            avg = np.where(cnts > 0, sums / np.maximum(cnts, 1e-12), -1.0)
        conflict = (views @ views.T) > 0
        size = views.sum(1)
        thin = cnts < cfg.link_support * np.minimum(size[:, None], size[None, :])
        avg[conflict | thin] = -1.0
        avg[~alive, :] = -1.0
        avg[:, ~alive] = -1.0
        np.fill_diagonal(avg, -1.0)
        best = avg.argmax(1)
        val = avg[np.arange(m), best]
        mutual = (best[best] == np.arange(m)) & (val >= cfg.link_affinity) & alive
        pairs = [(i, int(best[i])) for i in np.nonzero(mutual)[0] if i < best[i]]
        if not pairs:
            break
        for i, j in pairs:  # keep i, fold j into it
            sums[i] += sums[j]
            sums[:, i] += sums[:, j]
            cnts[i] += cnts[j]
            cnts[:, i] += cnts[:, j]
            views[i] += views[j]
            alive[j] = False
            comp[comp == j] = i
    return comp


def _informative(mass: sp.spmatrix, pooled: sp.spmatrix, seen: sp.spmatrix, cfg: LiftConfig) -> np.ndarray:
    """(K, K) bool: each of two clusters puts at least ``cfg.overlap_share`` of its weight on Gaussians
    that the other's views see (opposite walls share only floaters, and are not compared)."""
    seen_by = _seen_by(mass, seen, pooled, cfg)
    return (seen_by >= cfg.overlap_share) & (seen_by.T >= cfg.overlap_share)


def merge_clusters(ev: Evidence, comp: np.ndarray, cfg: LiftConfig) -> np.ndarray:
    """(M,) clusters after joining those that are one object seen from views no cluster shares.

    Each cluster acts as one mask over all its views: a Gaussian's membership is its weight inside the
    cluster's masks over its weight in the cluster's views, and two clusters' affinity is the soft
    Jaccard index of :func:`mask_affinity` over those pooled weights. A large object whose masks first
    formed several clusters (a floor seen from all sides) is joined back; two objects seen together in
    any view are never joined (their masks there are distinct)."""
    reps, inv = np.unique(comp, return_inverse=True)
    while len(reps) > 1:
        k = len(reps)
        member = sp.csr_matrix((np.ones(len(inv)), (np.arange(len(inv)), inv)), shape=(len(inv), k))
        mass = (ev.mass.tocsr() @ member).tocsc()  # (N, K) weight inside each cluster's masks
        views = sp.csr_matrix((np.ones(len(inv)), (ev.view, inv)), shape=(ev.num_views, k))
        views.data[:] = 1.0
        views = (views > 0).astype(np.float64)  # (V, K) the views each cluster has a mask in
        pooled = (ev.seen.tocsr() @ views).tocsc()  # (N, K) weight in the cluster's views
        conflict = (views.T @ views).toarray() > 0
        x = mass.multiply(sp.csc_matrix(1.0 / np.sqrt(np.maximum(pooled.toarray(), 1e-12)))).tocsc()
        root = pooled.sqrt()
        num = (x.T @ x).toarray()
        sq = x.multiply(mass.multiply(sp.csc_matrix(1.0 / np.maximum(pooled.toarray(), 1e-12)))).T
        aff = _cosine(num, sq @ root, np.arange(k), np.arange(k))
        aff[conflict | ~_informative(mass, pooled, ev.seen, cfg)] = -1.0
        np.fill_diagonal(aff, -1.0)
        best = aff.argmax(1)
        val = aff[np.arange(k), best]
        mutual = (best[best] == np.arange(k)) & (val >= cfg.merge_affinity)
        pairs = [(i, int(best[i])) for i in np.nonzero(mutual)[0] if i < best[i]]
        if not pairs:
            break
        for i, j in pairs:
            inv[inv == j] = i
        reps, inv = np.unique(inv, return_inverse=True)
    return inv


def join_adjacent(ev: Evidence, comp: np.ndarray, neighbours: np.ndarray, cfg: LiftConfig) -> np.ndarray:
    """(M,) clusters after joining those that no view shows together and that touch in 3D: the pieces of
    a floor, each seen by its own set of views, see too few common Gaussians for :func:`merge_clusters`.

    A cluster's core is the Gaussians holding at least ``cfg.core_share`` of their weight in its views
    inside its masks; among the ``neighbours`` edges (3D nearest neighbours) that leave a cluster's core
    for another cluster's core, the share that reaches cluster ``j`` is the cluster's contact with ``j``.
    A cluster joins the one it has most contact with when that is at least ``cfg.adjacent_share`` and
    no view holds masks of both (two objects seen together are never joined)."""
    if cfg.adjacent_share > 1.0 or len(comp) == 0:
        return comp
    reps, inv = np.unique(comp, return_inverse=True)
    n = ev.mass.shape[0]
    while len(reps) > 1:
        k = len(reps)
        member = sp.csr_matrix((np.ones(len(inv)), (np.arange(len(inv)), inv)), shape=(len(inv), k))
        mass = (ev.mass.tocsr() @ member).tocoo()  # (N, K) weight inside each cluster's masks
        views = sp.csr_matrix((np.ones(len(inv)), (ev.view, inv)), shape=(ev.num_views, k))
        views = (views > 0).astype(np.float64)
        pooled = (ev.seen.tocsr() @ views).tocsr()  # (N, K) weight in the cluster's views
        q = mass.data / np.maximum(np.asarray(pooled[mass.row, mass.col]).ravel(), 1e-12)
        owner = np.full(n, -1, np.int64)
        best_q = np.zeros(n)
        order = np.argsort(q, kind="stable")  # the largest membership written last wins
        keep = q[order] >= cfg.core_share
        owner[mass.row[order][keep]] = mass.col[order][keep]
        best_q[mass.row[order][keep]] = q[order][keep]
        a = np.repeat(owner, neighbours.shape[1])
        b = owner[neighbours.ravel()]
        cross = (a >= 0) & (b >= 0) & (a != b)
        contact = sp.coo_matrix((np.ones(int(cross.sum())), (a[cross], b[cross])), shape=(k, k)).toarray()
        out = contact.sum(1)
        share = contact / np.maximum(out, 1)[:, None]
        conflict = (views.T @ views).toarray() > 0
        share[conflict] = 0.0
        np.fill_diagonal(share, 0.0)
        best = share.argmax(1)
        val = share[np.arange(k), best]
        done = np.zeros(k, bool)
        merged = False
        for i in np.argsort(-val, kind="stable"):
            j = int(best[i])
            if val[i] < cfg.adjacent_share or done[i] or done[j]:
                continue
            inv[inv == i] = j
            done[i] = done[j] = True
            merged = True
        if not merged:
            break
        reps, inv = np.unique(inv, return_inverse=True)
    return inv


def vote_labels(
    ev: Evidence,
    mask_object: np.ndarray,
    num_objects: int,
    cfg: LiftConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) label (0 = no object) and (N, K) vote shares of every Gaussian.

    ``mask_object``: (M,) object 1..K of each mask, 0 for masks of no object (their weight votes for
    nothing). A Gaussian's share for ``k`` is its weight inside ``k``'s masks over its weight inside any
    object's masks plus on unmasked pixels; it takes ``k`` when that share is at least
    ``cfg.label_share`` (otherwise it is ambiguous, or mostly background, and has no label)."""
    n = ev.mass.shape[0]
    k = num_objects
    if k == 0:
        return np.zeros(n, np.int64), np.zeros((n, 0), np.float32)
    sel = mask_object > 0
    assign = sp.csr_matrix(
        (np.ones(int(sel.sum())), (np.nonzero(sel)[0], mask_object[sel] - 1)), shape=(len(mask_object), k)
    )
    votes = (ev.mass.tocsr() @ assign).toarray()  # (N, K)
    total = votes.sum(1) + ev.unmasked
    share = votes / np.maximum(total, 1e-12)[:, None]
    top = share.argmax(1)
    top_share = share[np.arange(n), top]
    labelled = (top_share >= cfg.label_share) & (total > 0)
    labels = np.where(labelled, top + 1, 0).astype(np.int64)
    return labels, share.astype(np.float32)


def merged_masks(
    ev: Evidence,
    labels: np.ndarray,
    mask_object: np.ndarray,
    num_objects: int,
    cfg: LiftConfig,
) -> np.ndarray:
    """(M, K) bool: mask ``j`` of one object covers object ``k`` (``cfg.cover_share`` of the weight that
    ``k``'s Gaussians carry in ``j``'s view, and at least ``cfg.cover_min_weight`` pixels of it). ``k``'s
    Gaussians: those labelled ``k``."""
    m = ev.mass.shape[1]
    if num_objects < 2 or m == 0:
        return np.zeros((m, max(num_objects, 0)), bool)
    on = labels > 0
    rows = np.nonzero(on)[0]
    member = sp.csr_matrix((np.ones(len(rows)), (rows, labels[on] - 1)), shape=(len(labels), num_objects))
    inside = np.asarray((ev.mass.tocsc().T @ member).toarray())  # (M, K) weight of k's Gaussians in j
    in_view = np.asarray((member.T @ ev.seen.tocsr()).toarray())[:, ev.view].T  # (M, K) in j's view
    cover = inside / np.maximum(in_view, 1e-12)
    other = np.arange(num_objects)[None, :] + 1 != mask_object[:, None]
    hit = other & (cover >= cfg.cover_share) & (inside >= cfg.cover_min_weight)
    return hit & (mask_object > 0)[:, None]


def reassign_masks(
    ev: Evidence, labels: np.ndarray, num_objects: int, current: np.ndarray, cfg: LiftConfig
) -> np.ndarray:
    """(M,) object of every mask, re-decided from the Gaussians' labels.

    A mask's affinity to object ``k`` is the cosine, over the Gaussians its view sees (each weighing its
    blend weight there), between its memberships and ``k``'s labelled Gaussians. It takes the closest
    object when that cosine is at least ``cfg.link_affinity`` and the runner-up's is below
    ``cfg.mask_runner_up`` (a mask two objects were merged into, close to both, then votes for neither; a
    mask that matching left alone joins the object it lies on)."""
    m = ev.mass.shape[1]
    if num_objects == 0 or m == 0:
        return np.zeros(m, np.int64)
    on = labels > 0
    rows = np.nonzero(on)[0]
    onehot = sp.csr_matrix((np.ones(len(rows)), (rows, labels[on] - 1)), shape=(len(labels), num_objects))
    e = ev.mass.tocsc()
    num = np.asarray((e.T @ onehot).toarray())  # (M, K) sum_g E[g, j] 1[label g = k]
    e_coo = e.tocoo()
    own = np.asarray(ev.seen.tocsr()[e_coo.row, ev.view[e_coo.col]]).ravel()
    norm_j = np.bincount(e_coo.col, weights=e_coo.data**2 / np.maximum(own, 1e-12), minlength=m)
    norm_k = np.asarray((onehot.T @ ev.seen.tocsr()).toarray())[:, ev.view].T  # (M, K) in j's view
    cos = num / np.sqrt(np.maximum(norm_j[:, None] * norm_k, 1e-24))
    order = np.argsort(-cos, axis=1)
    best = cos[np.arange(m), order[:, 0]]
    second = cos[np.arange(m), order[:, 1]] if num_objects > 1 else np.zeros(m)
    joined = np.where((best >= cfg.link_affinity) & (second < cfg.mask_runner_up), order[:, 0] + 1, 0)
    # a matched mask keeps its object unless another object is close to it as well (a merged mask)
    has = current > 0
    own = cos[np.arange(m), np.maximum(current, 1) - 1]
    rival = np.where(order[:, 0] + 1 == current, second, best)
    keep = has & (rival < cfg.mask_runner_up) & (own > 0)
    return np.where(has, np.where(keep, current, 0), joined).astype(np.int64)


def _keep_won(
    ev: Evidence,
    labels: np.ndarray,
    shares: np.ndarray,
    mask_object: np.ndarray,
    num: int,
    cfg: LiftConfig,
) -> tuple[np.ndarray, int]:
    """Objects whose Gaussians carry less than ``cfg.min_object_weight`` of blend weight inside the
    object's masks (pixels, summed over views) are dropped (a cluster of masks that two objects were
    merged into wins none of their Gaussians); their masks then vote for nothing, and the others are
    numbered 1.. by decreasing weight. Returns the new (M,) mask objects and their number."""
    if num == 0:
        return mask_object, 0
    total = np.asarray(ev.mass.sum(1)).ravel() + ev.unmasked  # (N,)
    on = labels > 0
    won = np.bincount(labels[on] - 1, weights=(shares[on, labels[on] - 1] * total[on]), minlength=num)
    order = [int(k) for k in np.argsort(-won, kind="stable") if won[k] >= cfg.min_object_weight]
    remap = np.zeros(num + 1, np.int64)
    for i, k in enumerate(order):
        remap[k + 1] = i + 1
    return remap[mask_object], len(order)


@dataclass(frozen=True)
class Lifting:
    """The lifting's result: globally consistent ids per view and a label per Gaussian."""

    id_maps: list[np.ndarray]
    """Per view (H, W) int32 global ids (0 = no mask, or a mask of no object)."""
    num_objects: int
    """Global ids run from 1 to ``num_objects``."""
    labels: np.ndarray
    """(N,) int64 object of every Gaussian, 0 = none (ambiguous, background, or seen by no view)."""
    mask_assignment: list[dict[int, int]]
    """Per view: mask id -> global id (0 when the mask belongs to no object)."""

    @property
    def gaussian_sets(self) -> dict[int, np.ndarray]:
        """Global id -> indices of its Gaussians."""
        return {k: np.nonzero(self.labels == k)[0] for k in range(1, self.num_objects + 1)}


def nearest_neighbours(means: np.ndarray, k: int) -> np.ndarray:
    """(N, k) int64 each Gaussian's ``k`` nearest other Gaussians (by centre, in 3D)."""
    from scipy.spatial import cKDTree

    k = min(k, max(len(means) - 1, 0))
    if k == 0:
        return np.zeros((len(means), 0), np.int64)
    _, nb = cKDTree(means).query(means, k=k + 1)
    return np.asarray(nb[:, 1:], np.int64)


def fill_unseen(
    neighbours: np.ndarray, labels: np.ndarray, weight: np.ndarray, cfg: LiftConfig
) -> np.ndarray:
    """(N,) labels where every Gaussian that no training view sees (its blend weight over all views below
    ``cfg.unseen_weight`` pixels: the inside of an object, the face it stands on) takes the label most of
    its ``neighbours`` (its ``cfg.fill_k`` nearest Gaussians) carry, when at least ``cfg.fill_share`` of them carry it, ring
    by ring (``cfg.fill_rounds``). It then goes with its object when the object is removed or restyled.
    A Gaussian some view sees keeps its vote, so an ambiguous one is never filled."""
    unseen = weight < cfg.unseen_weight
    if cfg.fill_rounds == 0 or not unseen.any() or (labels > 0).sum() == 0 or neighbours.shape[1] == 0:
        return labels
    idx = np.nonzero(unseen)[0]
    nb = neighbours[idx]  # (U, k)
    out = labels.copy()
    for _ in range(cfg.fill_rounds):
        lab = out[nb]  # (U, k)
        k = int(out.max()) + 1
        counts = np.zeros((len(idx), k), np.int64)
        np.add.at(counts, (np.repeat(np.arange(len(idx)), nb.shape[1]), lab.ravel()), 1)
        counts[:, 0] = 0  # neighbours of no object do not vote
        best = counts.argmax(1)
        take = (counts[np.arange(len(idx)), best] >= cfg.fill_share * nb.shape[1]) & (out[idx] == 0)
        if not take.any():
            break
        out[idx[take]] = best[take]
    return out


def decide(
    ev: Evidence, cfg: LiftConfig, *, associated: bool = False, neighbours: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """From the stacked evidence to (N,) labels, (N, K) vote shares, (M,) object of every mask (0: of
    none, or a merge of two objects) and the number of objects (steps 2 and 3 of the module doc)."""
    if associated:  # ids already consistent across views: each id is one object
        comp = ev.local_id.copy()
    else:
        aff, informative = mask_affinity(ev, cfg)
        comp = merge_clusters(ev, cluster_masks(aff, informative, ev.view, cfg), cfg)
        if neighbours is not None:
            comp = join_adjacent(ev, comp, neighbours, cfg)
    # candidate objects: clusters of masks from at least ``min_views`` views
    reps, count = np.unique(comp, return_counts=True)
    cand = reps[count >= cfg.min_views]
    mask_object = np.zeros(len(comp), np.int64)
    for i, r in enumerate(cand):
        mask_object[comp == r] = i + 1
    num = len(cand)
    labels, shares = vote_labels(ev, mask_object, num, cfg)
    mask_object, num = _keep_won(ev, labels, shares, mask_object, num, cfg)
    labels, shares = vote_labels(ev, mask_object, num, cfg)
    for _ in range(0 if associated else cfg.reassign_rounds):
        new = reassign_masks(ev, labels, num, mask_object, cfg)
        if np.array_equal(new, mask_object):
            break
        mask_object = new
        labels, shares = vote_labels(ev, mask_object, num, cfg)
    mask_object, num = _keep_won(ev, labels, shares, mask_object, num, cfg)
    labels, shares = vote_labels(ev, mask_object, num, cfg)
    voting = mask_object
    for _ in range(cfg.cover_rounds):
        voting = np.where(merged_masks(ev, labels, mask_object, num, cfg).any(1), 0, mask_object)
        labels, shares = vote_labels(ev, voting, num, cfg)
    return labels, shares, voting, num


def lift_masks(
    scene: GaussianScene,
    cameras: Cameras,
    masks: Sequence[np.ndarray],
    *,
    cfg: LiftConfig = LiftConfig(),
    backend: str = "auto",
    progress: bool = False,
    associated: bool = False,
) -> Lifting:
    """Lift per-view instance masks (ids arbitrary per view) onto the Gaussians (see the module doc).

    Args:
        scene: the Gaussians (geometry is only read).
        cameras: C views; each is resized to its mask's resolution.
        masks: C id maps (H, W) int, 0 = no mask, ids arbitrary per view (``associated``: the same id
            is the same object in every view, and masks are not matched).
    """
    assert len(masks) == len(cameras), (len(masks), len(cameras))
    it: Iterable[int] = range(len(cameras))
    if progress:
        from realm._progress import track

        it = track(range(len(cameras)), description="lifting: blend weights per mask")
    per_view = []
    for v in it:
        h, w = masks[v].shape
        cam = cameras[v].resized_to(w, h)
        per_view.append(view_evidence(scene, cam, masks[v], backend=backend))
    ev = Evidence.stack(per_view)
    del per_view
    neighbours = nearest_neighbours(scene.means.detach().cpu().numpy(), cfg.fill_k)
    labels, _, mask_object, num = decide(ev, cfg, associated=associated, neighbours=neighbours)
    labels = fill_unseen(neighbours, labels, np.asarray(ev.seen.sum(1)).ravel(), cfg)
    assignment: list[dict[int, int]] = [{} for _ in masks]
    for j in range(len(mask_object)):
        assignment[int(ev.view[j])][int(ev.local_id[j])] = int(mask_object[j])
    id_maps = []
    for v, m in enumerate(masks):
        lut = np.zeros(int(m.max()) + 1 if m.size else 1, np.int32)
        for lb, g in assignment[v].items():
            if lb < len(lut):
                lut[lb] = g
        id_maps.append(lut[m])
    return Lifting(id_maps=id_maps, num_objects=num, labels=labels, mask_assignment=assignment)


def labels_field(lifting: Lifting, *, sharpness: float):
    """An :class:`realm.field.IdentityField` whose features are the lifting's labels themselves: a
    labelled Gaussian's feature is the one-hot of its object, an unlabelled one's is zero (it adds nothing
    to a rendered id map and :meth:`~realm.field.IdentityField.gaussian_labels` gives it 0), and the
    classifier is ``sharpness`` times the identity (a Gaussian's confidence in its object: 1 for a
    labelled one, ``1 / K`` for an unlabelled one; a pixel's, the share of its labelled weight)."""
    from realm.field._field import IdentityField

    k = lifting.num_objects
    n = len(lifting.labels)
    feats = torch.zeros(n, max(k, 1))
    lab = torch.as_tensor(lifting.labels)
    on = lab > 0
    feats[on, lab[on] - 1] = 1.0
    return IdentityField(feats, sharpness * torch.eye(k, max(k, 1)), torch.zeros(k), kind="labels")
