"""Scoring queries about zero, one or several objects ("all the mugs", "the bowl and the spoon", "the knife"
when there is none).

Everything takes plain data, so any method's output can be scored:

* a prediction is a sequence of **predicted targets**, each a mapping ``view -> (H, W) mask`` (bool, or
  uint8 grey levels as in :func:`realm.eval.binarize`; a view it lacks is an empty mask there), plus
  whether the method said "not found";
* the ground truth is a mapping ``object name -> {view -> mask}`` of the objects the query means
  (a view an object lacks is an empty mask there; ``{}`` for an absent object).

Per query (:func:`score_set_query`):

* **union IoU / boundary IoU**: per scored view, the union of the predicted targets' masks against the
  union of the named objects' masks; averaged over the views (by default every view where some named
  object has a mask);
* **per-target IoU**: predicted targets are matched one-to-one to named objects by maximum total IoU
  (Hungarian, :func:`match_targets`) where IoU(i, j) is predicted target i's mean IoU with object j over
  j's views; an object left unmatched scores 0;
* **target-set precision / recall**: a matched pair with IoU >= ``match_iou`` is a true positive;
  precision = TP / predicted targets, recall = TP / named objects (each 1.0 when its denominator is 0,
  so an empty answer to an absent-object query is perfect);
* **absent queries** (no named object) are right exactly when the method said "not found".

:func:`score_target_ids` does the set part from instance ids alone (when a method names ids), and
:func:`aggregate_set_queries` averages many queries into one :class:`SetQueryTable`.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from realm.errors import ConfigError
from realm.eval._metrics import MaskLike, MetricConfig, binarize, score_view

MATCH_IOU = 0.5
"""A predicted target counts as finding a named object when their IoU is at least this (COCO's 0.5)."""


@dataclass(frozen=True)
class SetScoreConfig:
    """How set queries are scored."""

    match_iou: float = MATCH_IOU
    """IoU a matched (predicted target, named object) pair needs to be a true positive."""
    metric: MetricConfig = MetricConfig()
    """Mask binarisation, boundary width and the both-empty score (as for single objects)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.match_iou <= 1.0:
            raise ConfigError(f"SetScoreConfig.match_iou={self.match_iou!r}: must be in (0, 1]")


@dataclass(frozen=True)
class TargetScore:
    """One named object of a query, and the predicted target matched to it."""

    object: str
    """Ground-truth object name."""
    matched: int | None
    """Index of the matched predicted target, or None when unmatched."""
    iou: float
    """Mean IoU over the object's views with its matched target (0 when unmatched)."""
    biou: float
    """Mean boundary IoU, likewise."""
    n_views: int
    """Views the object has a mask in."""


@dataclass(frozen=True)
class SetQueryScore:
    """The scores of one query about zero, one or several objects."""

    query: str
    targets: tuple[str, ...]
    """The named objects (empty: an absent-object query)."""
    n_pred: int
    """Predicted targets."""
    said_absent: bool
    """Whether the method said "not found"."""
    union_iou: float
    """Mean over the scored views of IoU(union of predictions, union of named objects); 0 when absent."""
    union_biou: float
    """The same for boundary IoU."""
    per_target: tuple[TargetScore, ...]
    tp: int
    """Matched pairs with IoU >= match_iou."""
    precision: float
    recall: float
    n_views: int
    """Views scored for the union."""

    @property
    def absent(self) -> bool:
        """Whether the query names no object."""
        return not self.targets

    @property
    def correct_absent(self) -> bool | None:
        """For an absent-object query: whether the method said "not found"; None otherwise."""
        return self.said_absent if self.absent else None


def target_iou_matrix(
    preds: Sequence[Mapping[str, MaskLike]],
    gts: Mapping[str, Mapping[str, MaskLike]],
    *,
    config: MetricConfig = MetricConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """(IoU, boundary IoU), each (len(preds), len(gts)) float64: entry (i, j) is the mean over object j's
    views of predicted target i's IoU with it (an object with no view: 0)."""
    iou = np.zeros((len(preds), len(gts)))
    biou = np.zeros_like(iou)
    for j, views in enumerate(gts.values()):
        if not views:
            continue
        for i, pred in enumerate(preds):
            scores = [_ious(pred.get(v), g, config) for v, g in views.items()]
            iou[i, j] = float(np.mean([s[0] for s in scores]))
            biou[i, j] = float(np.mean([s[1] for s in scores]))
    return iou, biou


def match_targets(iou: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one (predicted, named) index pairs of maximum total IoU (Hungarian); pairs of IoU 0 are
    left out. ``iou``: (P, G)."""
    iou = np.asarray(iou, dtype=np.float64)
    if iou.ndim != 2:
        raise ConfigError(f"IoU matrix must be 2-D (predicted, named), got shape {iou.shape}")
    if iou.size == 0:
        return []
    rows, cols = linear_sum_assignment(iou, maximize=True)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if iou[r, c] > 0]


def score_set_query(
    preds: Sequence[Mapping[str, MaskLike]],
    gts: Mapping[str, Mapping[str, MaskLike]],
    *,
    query: str = "",
    said_absent: bool | None = None,
    views: Iterable[str] | None = None,
    config: SetScoreConfig = SetScoreConfig(),
) -> SetQueryScore:
    """Score one query (see the module notes).

    ``preds``: one ``{view: mask}`` per predicted target; ``gts``: named object -> ``{view: mask}``
    (``{}`` for an absent-object query); ``said_absent``: whether the method answered "not found"
    (default: it predicted no target); ``views``: the views the union is scored in (default: every view
    some named object has a mask in).
    """
    said = (len(preds) == 0) if said_absent is None else bool(said_absent)
    preds = [] if said else list(preds)
    names = tuple(gts)
    iou, biou = target_iou_matrix(preds, gts, config=config.metric)
    pairs = match_targets(iou)
    by_gt = {j: i for i, j in pairs}
    per_target = tuple(
        TargetScore(
            object=name,
            matched=by_gt.get(j),
            iou=float(iou[by_gt[j], j]) if j in by_gt else 0.0,
            biou=float(biou[by_gt[j], j]) if j in by_gt else 0.0,
            n_views=len(gts[name]),
        )
        for j, name in enumerate(names)
    )
    tp = sum(1 for i, j in pairs if iou[i, j] >= config.match_iou)
    scored = list(views) if views is not None else sorted({v for m in gts.values() for v in m})
    thr = config.metric.threshold
    union = [
        _ious(
            _union([p.get(v) for p in preds], thr),
            _union([g.get(v) for g in gts.values()], thr),
            config.metric,
        )
        for v in scored
    ]
    union = union if names else []
    return SetQueryScore(
        query=query,
        targets=names,
        n_pred=len(preds),
        said_absent=said,
        union_iou=float(np.mean([u[0] for u in union])) if union else 0.0,
        union_biou=float(np.mean([u[1] for u in union])) if union else 0.0,
        per_target=per_target,
        tp=tp,
        precision=tp / len(preds) if preds else 1.0,
        recall=tp / len(names) if names else 1.0,
        n_views=len(union),
    )


def target_masks(
    targets: Iterable[str], masks_by_view: Mapping[str, Mapping[str, MaskLike]]
) -> dict[str, dict[str, MaskLike]]:
    """The ground truth of :func:`score_set_query` from per-view object masks: ``{view: {object: mask}}``
    (e.g. ``GroundTruth.test_masks(view)`` for every test view) -> ``{target: {view: mask}}``, keeping
    the views where each target has a mask (``targets`` empty: ``{}``, an absent-object query)."""
    return {t: {v: m[t] for v, m in masks_by_view.items() if t in m} for t in targets}


@dataclass(frozen=True)
class IdSetScore:
    """Target-set precision / recall from instance ids."""

    tp: int
    n_pred: int
    n_gt: int
    precision: float
    """TP / predicted ids (1.0 when none is predicted)."""
    recall: float
    """TP / ground-truth ids (1.0 when there is none)."""


def score_target_ids(pred_ids: Iterable[Hashable], gt_ids: Iterable[Hashable]) -> IdSetScore:
    """Precision / recall of the set of ids a method names against the ids the query means (repeats
    count once)."""
    pred, gt = set(pred_ids), set(gt_ids)
    tp = len(pred & gt)
    return IdSetScore(tp, len(pred), len(gt), tp / len(pred) if pred else 1.0, tp / len(gt) if gt else 1.0)


@dataclass(frozen=True)
class SetQueryTable:
    """Many set queries averaged: multi-target (present) queries and absent-object queries apart."""

    n_present: int
    """Queries naming at least one object."""
    miou: float
    """Mean union IoU over present queries."""
    mbiou: float
    """Mean union boundary IoU over present queries."""
    target_miou: float
    """Mean per-target IoU over every named object of every present query."""
    precision: float
    """Mean target-set precision over present queries."""
    recall: float
    """Mean target-set recall over present queries."""
    false_absent_rate: float
    """Share of present queries answered "not found"."""
    n_absent: int
    """Absent-object queries."""
    absent_accuracy: float
    """Share of absent-object queries answered "not found"."""
    queries: tuple[SetQueryScore, ...]

    def to_dict(self) -> dict:
        """Plain JSON-ready data (the per-query scores under ``"queries"``)."""
        d = asdict(self)
        d["queries"] = [asdict(q) for q in self.queries]
        return d

    def to_markdown(self, *, digits: int = 1) -> str:
        """Two small Markdown tables (present and absent queries), percentages."""

        def pct(v: float) -> str:
            return "-" if np.isnan(v) else f"{100.0 * v:.{digits}f}"

        return "\n".join(
            [
                "| queries | mIoU (union) | mBIoU (union) | per-target mIoU | precision | recall | said not found |",
                "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
                f"| {self.n_present} | {pct(self.miou)} | {pct(self.mbiou)} | {pct(self.target_miou)} | "
                f"{pct(self.precision)} | {pct(self.recall)} | {pct(self.false_absent_rate)} |",
                "",
                "| absent-object queries | said not found |",
                "| ---: | ---: |",
                f"| {self.n_absent} | {pct(self.absent_accuracy)} |",
                "",
            ]
        )


def aggregate_set_queries(scores: Iterable[SetQueryScore]) -> SetQueryTable:
    """Average per-query scores (NaN for a mean over no query); ConfigError when there is no query."""
    scores = tuple(scores)
    if not scores:
        raise ConfigError("no set-query scores to aggregate")
    present = [s for s in scores if not s.absent]
    absent = [s for s in scores if s.absent]

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    return SetQueryTable(
        n_present=len(present),
        miou=mean([s.union_iou for s in present]),
        mbiou=mean([s.union_biou for s in present]),
        target_miou=mean([t.iou for s in present for t in s.per_target]),
        precision=mean([s.precision for s in present]),
        recall=mean([s.recall for s in present]),
        false_absent_rate=mean([float(s.said_absent) for s in present]),
        n_absent=len(absent),
        absent_accuracy=mean([float(s.said_absent) for s in absent]),
        queries=scores,
    )


# ------------------------------------------------------------------------------------------ helpers


def _ious(pred: MaskLike | None, gt: MaskLike | None, config: MetricConfig) -> tuple[float, float]:
    """(IoU, boundary IoU) of a prediction resized to the ground truth (None: an empty mask)."""
    if gt is None:  # no named object in this view: an empty ground truth of the prediction's size
        if pred is None:
            return config.both_empty, config.both_empty
        gt = np.zeros(binarize(pred, threshold=config.threshold).shape, bool)
    s = score_view(pred, gt, obj="", view="", config=config)
    return s.iou, s.biou


def _union(masks: Sequence[MaskLike | None], threshold: int) -> np.ndarray | None:
    """OR of the given masks (None entries skipped; sizes must agree); None when there is none."""
    out: np.ndarray | None = None
    for m in masks:
        if m is None:
            continue
        b = binarize(m, threshold=threshold)
        if out is not None and out.shape != b.shape:
            raise ConfigError(f"masks of one view differ in size: {out.shape} and {b.shape}")
        out = b.copy() if out is None else out | b
    return out
