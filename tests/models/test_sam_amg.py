"""SAM automatic mask generation: the pure pieces on hand-made data, the pipeline on a tiny random SAM."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from realm.errors import ConfigError
from realm.models import (
    AmgConfig,
    AmgMask,
    SamAutomaticMaskGenerator,
    box_nms,
    masks_to_instance_ids,
    remove_small_regions,
    sam_instance_masks,
)
from realm.models._sam_amg import box_iou, build_point_grid, masks_to_boxes, stability_score
from realm.models._types import InstanceMasks

# --------------------------------------------------------------------------- pure helpers


def test_point_grid_is_cell_centres_row_major():
    g = build_point_grid(4)
    assert g.shape == (16, 2)
    np.testing.assert_allclose(g[0], [0.125, 0.125])
    np.testing.assert_allclose(g[1], [0.375, 0.125])  # x varies fastest
    np.testing.assert_allclose(g[-1], [0.875, 0.875])
    np.testing.assert_allclose(build_point_grid(1), [[0.5, 0.5]])


def test_stability_score_on_a_ramp():
    # logits 0..9 along x on a 1x10 image: > t+1 keeps values >= 2 (8 px), > t-1 keeps >= 0 (10 px)
    logits = torch.arange(10, dtype=torch.float32).view(1, 1, 10).expand(2, 1, 10).clone()
    logits[1] -= 100.0  # nothing above t - offset: defined as 0
    s = stability_score(logits, 0.5, 1.0)
    torch.testing.assert_close(s, torch.tensor([8 / 10, 0.0]))
    assert stability_score(logits[:1], 0.5, 0.0).item() == 1.0


def test_masks_to_boxes_continuous_xyxy():
    m = torch.zeros((3, 6, 8), dtype=torch.bool)
    m[0, 1:3, 2:5] = True  # rows 1-2, cols 2-4
    m[1, 5, 7] = True  # single bottom-right pixel
    boxes = masks_to_boxes(m)
    torch.testing.assert_close(boxes, torch.tensor([[2.0, 1, 5, 3], [7, 5, 8, 6], [0, 0, 0, 0]]))
    assert masks_to_boxes(torch.zeros((0, 4, 4), dtype=torch.bool)).shape == (0, 4)


def test_box_iou_hand_made():
    a = torch.tensor([[0.0, 0, 10, 10], [0, 0, 0, 0]])
    b = torch.tensor([[5.0, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30]])
    iou = box_iou(a, b)
    torch.testing.assert_close(iou[0], torch.tensor([50 / 150, 1.0, 0.0]))
    torch.testing.assert_close(iou[1], torch.zeros(3))  # empty box: 0, not NaN


def test_box_nms_hand_made():
    boxes = torch.tensor(
        [
            [0.0, 0, 10, 10],  # A 0.90
            [1.0, 1, 11, 11],  # B 0.80  IoU(A or D, B) = 81 / 119 = 0.68
            [20.0, 20, 30, 30],  # C 0.70
            [0.0, 0, 10, 10],  # D 0.95 duplicate of A
        ]
    )
    scores = torch.tensor([0.90, 0.80, 0.70, 0.95])
    assert box_nms(boxes, scores, 0.7).tolist() == [3, 1, 2]
    assert box_nms(boxes, scores, 0.5).tolist() == [3, 2]
    assert box_nms(boxes, scores, 1.0).tolist() == [3, 0, 1, 2]  # nothing above IoU 1
    assert box_nms(boxes[:0], scores[:0], 0.5).tolist() == []


def _nms_reference(boxes: np.ndarray, scores: np.ndarray, thresh: float) -> list[int]:
    def iou(p, q):
        iw = max(0.0, min(p[2], q[2]) - max(p[0], q[0]))
        ih = max(0.0, min(p[3], q[3]) - max(p[1], q[1]))
        inter = iw * ih
        union = (p[2] - p[0]) * (p[3] - p[1]) + (q[2] - q[0]) * (q[3] - q[1]) - inter
        return inter / union if union > 0 else 0.0

    remaining = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    while remaining:
        i = remaining.pop(0)
        keep.append(i)
        remaining = [j for j in remaining if iou(boxes[i], boxes[j]) <= thresh]
    return keep


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 30), seed=st.integers(0, 10_000), thresh=st.sampled_from([0.0, 0.3, 0.5, 0.7, 0.9]))
def test_box_nms_matches_a_plain_reference(n, seed, thresh):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 50, size=(n, 2))
    wh = rng.uniform(1, 30, size=(n, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1)
    scores = rng.integers(0, 5, size=n).astype(np.float64)  # many ties
    got = box_nms(torch.tensor(boxes), torch.tensor(scores), thresh).tolist()
    assert got == _nms_reference(boxes, scores, thresh)


def _blob_mask():
    m = np.zeros((20, 20), dtype=bool)
    m[2:14, 2:14] = True  # 144 px square
    m[6:8, 6:8] = False  # 4 px hole
    m[17:18, 15:18] = True  # 3 px island
    return m


def test_remove_small_regions_fills_holes_and_removes_islands():
    m = _blob_mask()
    filled, changed = remove_small_regions(m, 5, "holes")
    assert changed and filled[6:8, 6:8].all() and filled[17, 15:18].all()
    assert (filled & ~m).sum() == 4
    cleaned, changed = remove_small_regions(m, 5, "islands")
    assert changed and not cleaned[17, 15:18].any() and (m & ~cleaned).sum() == 3
    assert not cleaned[6:8, 6:8].any()  # the hole is not touched in islands mode
    # thresholds below the region sizes change nothing
    same, changed = remove_small_regions(m, 3, "islands")
    assert not changed and np.array_equal(same, m)
    same, changed = remove_small_regions(m, 4, "holes")
    assert not changed and np.array_equal(same, m)


def test_remove_small_regions_keeps_the_largest_when_all_islands_are_small():
    m = np.zeros((10, 10), dtype=bool)
    m[0, 0:2] = True  # 2 px
    m[5:7, 5:7] = True  # 4 px
    out, changed = remove_small_regions(m, 100, "islands")
    assert changed and out.sum() == 4 and out[5:7, 5:7].all()
    with pytest.raises(ConfigError):
        remove_small_regions(m, 5, "edges")


def test_remove_small_regions_uses_8_connectivity():
    m = np.zeros((6, 6), dtype=bool)
    m[1, 1] = m[2, 2] = m[3, 3] = True  # one diagonal region of 3 px
    out, changed = remove_small_regions(m, 3, "islands")
    assert not changed and np.array_equal(out, m)


def _amg(mask, iou):
    ys, xs = np.nonzero(mask)
    return AmgMask(mask, int(mask.sum()), (0.0, 0.0, 1.0, 1.0), iou, 1.0, (float(xs[0]), float(ys[0])))


def test_instance_ids_smaller_masks_on_top():
    big = np.zeros((8, 8), bool)
    big[:, :6] = True
    small = np.zeros((8, 8), bool)
    small[2:4, 2:4] = True
    hidden = np.zeros((8, 8), bool)
    hidden[3, 3] = True  # entirely covered by... nothing smaller, so it is painted last and visible
    ids = masks_to_instance_ids([_amg(small, 0.9), _amg(big, 0.5), _amg(hidden, 0.7)], hw=(8, 8))
    assert ids.dtype == np.int32 and ids.shape == (8, 8)
    assert ids[0, 0] == 1 and ids[7, 7] == 0  # the big mask got id 1, the uncovered corner is 0
    assert ids[2, 2] == 2 and ids[3, 3] == 3
    assert set(np.unique(ids)) == {0, 1, 2, 3}


def test_instance_ids_by_score_and_dropping_covered_masks():
    a = np.zeros((6, 6), bool)
    a[:3] = True
    b = np.zeros((6, 6), bool)
    b[1:2, 1:2] = True  # inside a
    ids = masks_to_instance_ids([_amg(a, 0.9), _amg(b, 0.2)], order="score")
    # a has the best score, so it is on top and b disappears; ids stay consecutive
    assert set(np.unique(ids)) == {0, 1} and (ids == 1).sum() == 18
    ids = masks_to_instance_ids(np.stack([a, b]), scores=[0.1, 0.9], order="score")
    assert ids[1, 1] == 2 and (ids == 1).sum() == 17
    # min_visible_area drops small leftovers
    ids = masks_to_instance_ids(np.stack([a, b]), min_visible_area=2)
    assert set(np.unique(ids)) == {0, 1} and ids[1, 1] == 0
    assert masks_to_instance_ids([], hw=(3, 4)).shape == (3, 4)
    with pytest.raises(ConfigError):
        masks_to_instance_ids(np.stack([a, b]), order="score")  # no scores
    with pytest.raises(ConfigError):
        masks_to_instance_ids(np.stack([a, b]), hw=(5, 5))


def test_amg_config_validation():
    with pytest.raises(ConfigError):
        AmgConfig(points_per_side=0)
    with pytest.raises(ConfigError):
        AmgConfig(box_nms_thresh=1.5)
    with pytest.raises(ConfigError):
        AmgConfig(min_mask_region_area=-1)


# --------------------------------------------------------------------------- pipeline on a tiny SAM

pytest.importorskip("transformers")

from _tiny import one_torch_thread, save_tiny_sam, save_tiny_sam2  # noqa: E402,F401

from realm.models import SamBoxSegmenter  # noqa: E402

NO_FILTERS = dict(
    points_per_side=6,
    points_per_batch=16,
    pred_iou_thresh=0.0,
    stability_score_thresh=0.0,
    box_nms_thresh=1.0,
    min_mask_region_area=0,
)


@pytest.fixture(scope="module")
def seg(tmp_path_factory):
    return SamBoxSegmenter(save_tiny_sam(tmp_path_factory.mktemp("amg_sam"), seed=3), device="cpu")


@pytest.fixture(scope="module")
def image():
    # smooth colour blobs, so a random encoder still sees structure
    yy, xx = np.mgrid[0:60, 0:90]
    img = np.stack([xx * 2.8, yy * 4.2, ((xx - 45) ** 2 + (yy - 30) ** 2) ** 0.5 * 4], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def candidates(seg, image):
    return SamAutomaticMaskGenerator(seg, **NO_FILTERS).generate(image)


def _key(m: AmgMask):
    return (m.point_xy, round(m.predicted_iou, 6), round(m.stability_score, 6))


def test_unfiltered_candidates_are_consistent(candidates, image):
    assert 0 < len(candidates) <= 3 * 36
    for m in candidates:
        assert m.mask.shape == image.shape[:2] and m.mask.dtype == np.bool_
        assert m.area == int(m.mask.sum()) > 0
        assert m.bbox_xyxy == tuple(masks_to_boxes(torch.from_numpy(m.mask[None]))[0].tolist())
        assert 0.0 <= m.stability_score <= 1.0
        assert 0 <= m.point_xy[0] <= 90 and 0 <= m.point_xy[1] <= 60
    ious = [m.predicted_iou for m in candidates]
    assert ious == sorted(ious, reverse=True)


def test_thresholds_above_one_leave_nothing(seg, image):
    assert (
        SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "stability_score_thresh": 1.01}).generate(image) == []
    )


def test_pred_iou_filter_keeps_exactly_the_candidates_above(seg, image, candidates):
    ious = np.array([m.predicted_iou for m in candidates])
    thr = float(np.median(ious))
    assert thr > 0  # (a threshold <= 0 disables the filter; the tiny model's IoUs are calibrated around 0.6)
    got = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "pred_iou_thresh": thr}).generate(image)
    assert sorted(map(_key, got)) == sorted(_key(m) for m in candidates if m.predicted_iou > thr)
    top = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "pred_iou_thresh": float(ious.max())})
    assert top.generate(image) == []


def test_stability_filter_keeps_exactly_the_stable_candidates(seg, image, candidates):
    stab = np.array([m.stability_score for m in candidates])
    thr = float(np.quantile(stab, 0.3))
    assert 0 < thr < stab.max()  # the tiny model's logits are calibrated to a realistic spread
    got = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "stability_score_thresh": thr}).generate(image)
    assert sorted(map(_key, got)) == sorted(_key(m) for m in candidates if m.stability_score >= thr)


def test_nms_removes_overlapping_boxes(seg, image, candidates):
    got = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "box_nms_thresh": 0.5}).generate(image)
    assert 0 < len(got) <= len(candidates)
    boxes = torch.tensor([m.bbox_xyxy for m in got])
    iou = box_iou(boxes, boxes) - torch.eye(len(got))
    assert float(iou.max()) <= 0.5 + 1e-6
    # exactly what box_nms keeps from the candidates
    cb = torch.tensor([m.bbox_xyxy for m in candidates])
    cs = torch.tensor([m.predicted_iou for m in candidates])
    expect = {_key(candidates[i]) for i in box_nms(cb, cs, 0.5).tolist()}
    assert set(map(_key, got)) == expect


def test_small_region_cleanup_leaves_no_small_regions(seg, image):
    area = 30
    got = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "min_mask_region_area": area}).generate(image)
    assert got
    for m in got:
        for mode in ("holes", "islands"):
            _, changed = remove_small_regions(m.mask, area, mode)
            assert not changed, mode
        assert m.bbox_xyxy == tuple(masks_to_boxes(torch.from_numpy(m.mask[None]))[0].tolist())


def test_one_embedding_per_image_and_id_map(seg, image):
    calls = []
    h = seg.model.vision_encoder.register_forward_hook(lambda *a: calls.append(1))
    try:
        seg.clear_cache()
        amg = SamAutomaticMaskGenerator(seg, points_per_side=8, points_per_batch=10)
        masks = amg.generate(image)
        assert len(calls) == 1  # 64 points in 7 decoder batches, one encoder pass
        ids = amg.generate_id_map(image)
        assert len(calls) == 1
        assert ids.shape == image.shape[:2] and ids.dtype == np.int32
        np.testing.assert_array_equal(ids, masks_to_instance_ids(masks, hw=image.shape[:2]))
    finally:
        h.remove()


def test_sam_instance_masks_yields_one_per_view(seg, image):
    amg = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "box_nms_thresh": 0.7})
    views = [("cam_a", image), ("cam_b", image[::-1].copy()), ("cam_c", image[:, ::-1].copy())]
    out = list(sam_instance_masks(iter(views), generator=amg, progress=False))
    assert [o.view for o in out] == ["cam_a", "cam_b", "cam_c"]
    for o, (_, img) in zip(out, views, strict=True):
        assert isinstance(o, InstanceMasks) and not o.associated
        assert o.ids.shape == img.shape[:2] and o.ids.dtype == np.int32
        present = np.unique(o.ids)
        assert present[0] >= 0 and list(present[present > 0]) == list(range(1, present.max() + 1))
    np.testing.assert_array_equal(out[0].ids, amg.generate_id_map(image))
    # with the progress bar (inside another live display, as the CLI might be)
    from rich.progress import Progress

    with Progress() as outer:
        outer.add_task("outer", total=1)
        shown = list(sam_instance_masks(views[:1], generator=amg, progress=True))
    np.testing.assert_array_equal(shown[0].ids, out[0].ids)


def test_generator_from_a_model_dir_and_option_errors(tmp_path):
    d = save_tiny_sam2(tmp_path / "sam2")
    amg = SamAutomaticMaskGenerator(d, device="cpu", points_per_side=4, pred_iou_thresh=0.0)
    assert amg.segmenter.model_type == "sam2" and amg.config.points_per_side == 4
    img = np.random.default_rng(0).integers(0, 256, size=(40, 50, 3), dtype=np.uint8)
    for m in amg.generate(img):
        assert m.mask.shape == (40, 50)
    with pytest.raises(ConfigError, match="unknown AmgConfig"):
        SamAutomaticMaskGenerator(amg.segmenter, points_per_sid=4)


def test_single_mask_mode_gives_one_candidate_per_point(seg, image):
    got = SamAutomaticMaskGenerator(seg, **{**NO_FILTERS, "multimask": False}).generate(image)
    points = [m.point_xy for m in got]
    assert len(points) == len(set(points)) <= 36
    assert all(a != b for a, b in itertools.combinations(points, 2))
