"""LMSeg: ground a query in one rendered view, turn the box into a mask, name the instance id."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from realm.models import BoxSegmenter, Grounder, Grounding, ViewContext, box_iou_xyxy, record_call


@dataclass
class LMSegResult:
    """Everything a report needs about one view's answer."""

    view: str
    """Camera name."""
    grounding: Grounding
    """The grounder's answer (box in this view's pixels, label, rationale, raw text)."""
    mask: np.ndarray | None = None
    """(H, W) bool box mask from the segmenter, or None."""
    target_id: int | None = None
    """The instance id covering most of the mask (None when not found)."""
    score: float = 0.0
    """Share of the mask covered by ``target_id``."""
    mask_score: float = 0.0
    """The segmenter's own confidence."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds: 'mllm' (grounder), 'sam' (segmenter), 'ids' (our intersection)."""

    def summary(self) -> dict[str, Any]:
        g = self.grounding
        return {
            "view": self.view,
            "found": bool(g.found and self.target_id is not None),
            "box_xyxy": [round(float(v), 2) for v in g.box_xyxy] if g.box_xyxy else None,
            "label": g.label,
            "category": g.category,
            "rationale": g.explanation,
            "id": self.target_id,
            "score": round(float(self.score), 4),
            "mask_score": round(float(self.mask_score), 4),
            "error": g.error,
            "raw_text": g.raw_text,
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
        }


def id_under_mask(
    mask: np.ndarray,
    id_map: np.ndarray,
    box_xyxy: Sequence[float] | None = None,
    *,
    min_share: float = 0.25,
) -> tuple[int | None, float]:
    """The id that ``mask`` names in ``id_map`` (0 ignored), and its share of the mask.

    Without a box: the id covering most of the mask. With the grounder's XYXY pixel box: among the ids
    covering at least ``min_share`` of the mask, the one maximising share x IoU(box, bounding box of
    that id's pixels in the mask); a mask that leaked into a neighbour then still names the object the
    box was drawn around (the leaked part does not fill the box).
    """
    assert mask.shape == id_map.shape, (mask.shape, id_map.shape)
    total = int(mask.sum())
    if total == 0:
        return None, 0.0
    vals = id_map[mask]
    vals = vals[vals > 0]
    if vals.size == 0:
        return None, 0.0
    ids, counts = np.unique(vals, return_counts=True)
    k = int(counts.argmax())
    if box_xyxy is not None:
        box = tuple(float(v) for v in box_xyxy)
        box = (min(box[0], box[2]), min(box[1], box[3]), max(box[0], box[2]), max(box[1], box[3]))
        best = -1.0
        for j in np.flatnonzero(counts >= min_share * total).tolist():
            ys, xs = np.nonzero(mask & (id_map == ids[j]))
            fit = box_iou_xyxy(
                box, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
            )
            if counts[j] / total * fit > best:
                best, k = counts[j] / total * fit, j
    return int(ids[k]), float(counts[k] / total)


def finish_lmseg(
    view: str,
    image: np.ndarray,
    id_map: np.ndarray,
    grounding: Grounding,
    segmenter: BoxSegmenter,
    *,
    context: ViewContext | None = None,
) -> LMSegResult:
    """Box -> mask -> id for one view whose grounding is known (``context``: the view's ground truth,
    for simulated models)."""
    res = LMSegResult(view=view, grounding=grounding, timings={"mllm": float(grounding.latency_s)})
    if not grounding.found or grounding.box_xyxy is None:
        return res
    t0 = time.perf_counter()
    kw = {} if context is None else {"context": context}
    bm = segmenter.segment(image, grounding.box_xyxy, image_key=view, **kw)
    if not getattr(segmenter, "records_calls", False):  # e.g. the simulated segmenter
        wh = (int(image.shape[1]), int(image.shape[0]))
        record_call("sam", issued=t0, image_wh=wh, orig_wh=wh)
    res.timings["sam"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    res.mask = bm.mask
    res.mask_score = float(bm.score)
    res.target_id, res.score = id_under_mask(bm.mask, id_map, grounding.box_xyxy)
    res.timings["ids"] = time.perf_counter() - t1
    return res


def lmseg(
    view: str,
    image: np.ndarray,
    id_map: np.ndarray,
    query: str,
    grounder: Grounder,
    segmenter: BoxSegmenter,
    *,
    context: ViewContext | None = None,
) -> LMSegResult:
    """LMSeg on one view: ground -> box mask -> intersect with the rendered id map -> id + score.

    image: (H, W, 3) uint8 render; id_map: (H, W) int rendered instance ids (0 = none); ``context``:
    the view's ground truth, for simulated models.
    """
    from realm.agent._round import RoundLimits, ViewJob, run_round

    job = ViewJob(view, image, id_map, context)
    return run_round(grounder, segmenter, query, [job], RoundLimits(concurrency=1)).answers[0]
