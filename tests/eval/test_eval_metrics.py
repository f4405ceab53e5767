"""Metrics vs hand-computed cases and vs a literal cv2 + PIL re-statement of GG's LERF-Mask evaluator."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pytest
from PIL import Image

from realm.errors import ConfigError, SceneFormatError
from realm.eval import (
    EvalTable,
    MetricConfig,
    ViewScore,
    aggregate,
    binarize,
    boundary_iou,
    boundary_width,
    mask_iou,
    mask_to_boundary,
    read_mask,
    resize_mask,
    score_view,
    score_views,
    write_mask,
)


def pic(rows: str) -> np.ndarray:
    """Bool mask from a picture: '#' foreground, '.' background, one line per row."""
    lines = [ln.strip() for ln in rows.strip().splitlines()]
    return np.array([[c == "#" for c in ln] for ln in lines], dtype=bool)


# ------------------------------------------------------------------------------------ binarisation
def test_binarize_threshold_is_strictly_above_128():
    grey = np.array([[0, 127, 128, 129, 255]], np.uint8)
    np.testing.assert_array_equal(binarize(grey), [[False, False, False, True, True]])
    np.testing.assert_array_equal(binarize(grey, threshold=0), [[False, True, True, True, True]])
    b = np.array([[True, False]])
    assert binarize(b) is b


@pytest.mark.parametrize(
    "bad", [np.ones((2, 2), np.int64), np.ones((2, 2), np.float32), np.ones((2, 2, 3), np.uint8)]
)
def test_binarize_refuses_ambiguous_arrays(bad):
    with pytest.raises(ConfigError):
        binarize(bad)


def test_read_mask_is_pil_grey_and_write_mask_roundtrips(tmp_path):
    m = pic("""
        #..
        .##
    """)
    write_mask(tmp_path / "m.png", m)
    grey = read_mask(tmp_path / "m.png")
    assert grey.dtype == np.uint8 and grey.shape == (2, 3)
    np.testing.assert_array_equal(grey, m * 255)
    # An RGB mask goes through PIL's luma (L = 299 R + 587 G + 114 B) / 1000, as GG's convert('L'):
    # pure red -> 76 (background), white -> 255, green -> 150 (foreground).
    rgb = np.zeros((1, 3, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    rgb[0, 1] = (255, 255, 255)
    rgb[0, 2] = (0, 255, 0)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    np.testing.assert_array_equal(read_mask(tmp_path / "rgb.png"), [[76, 255, 150]])
    np.testing.assert_array_equal(binarize(tmp_path / "rgb.png"), [[False, True, True]])
    (tmp_path / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(SceneFormatError, match="bad.png: unreadable"):
        read_mask(tmp_path / "bad.png")
    with pytest.raises(SceneFormatError, match="does not exist"):
        read_mask(tmp_path / "nope.png")


# ---------------------------------------------------------------------------------------- IoU
def test_mask_iou_hand_case():
    pred = pic("""
        ##..
        ##..
        ....
    """)
    gt = pic("""
        .##.
        .##.
        .##.
    """)
    # pred 4 px, gt 6 px, overlap 2 -> 2 / 8
    assert mask_iou(pred, gt) == pytest.approx(2 / 8)
    assert mask_iou(gt, pred) == pytest.approx(2 / 8)
    assert mask_iou(gt, gt) == 1.0
    grey = pred.astype(np.uint8) * 200
    assert mask_iou(grey, gt) == pytest.approx(2 / 8)


def test_resize_is_pil_nearest_pixel_centres():
    # 2x2 -> 4x4 duplicates every pixel into a 2x2 block.
    small = pic("""
        #.
        ..
    """)
    np.testing.assert_array_equal(resize_mask(small, height=4, width=4), pic("##..\n##..\n....\n...."))
    # 4x4 -> 2x2 samples the source pixel centres 1 and 3 (x_src = floor((x + 0.5) * 2)), not 0 and 2.
    at11 = np.zeros((4, 4), bool)
    at11[1, 1] = True
    at00 = np.zeros((4, 4), bool)
    at00[0, 0] = True
    np.testing.assert_array_equal(resize_mask(at11, height=2, width=2), small)
    assert not resize_mask(at00, height=2, width=2).any()
    # Different sizes: the prediction is brought to the ground truth's size.
    assert mask_iou(at11, small) == 1.0
    assert mask_iou(at00, small) == 0.0
    assert mask_iou(small, pic("##..\n##..\n....\n....")) == 1.0


# ---------------------------------------------------------------------------------- boundaries
def test_boundary_width_rounding():
    assert boundary_width(10, 10) == 1  # 0.02 * 14.1 = 0.28 -> 0 -> at least 1
    assert boundary_width(500, 500) == 14  # 0.02 * 707.1 = 14.1
    assert boundary_width(3, 4, 0.5) == 2  # 2.5 -> 2 (round half to even, as Python's round)
    assert boundary_width(3, 4, 0.7) == 4  # 3.5 -> 4
    assert boundary_width(1440, 1080) == 36  # LERF-Mask size: 0.02 * 1800 = 36


def test_boundary_of_interior_square_is_its_ring():
    m = pic("""
        .......
        .#####.
        .#####.
        .#####.
        .#####.
        .#####.
        .......
    """)
    expected = pic("""
        .......
        .#####.
        .#...#.
        .#...#.
        .#...#.
        .#####.
        .......
    """)
    np.testing.assert_array_equal(mask_to_boundary(m), expected)


def test_boundary_of_mask_touching_the_border_uses_zero_padding():
    # Full image: without GG's one-pixel zero padding nothing would erode and the boundary would be empty.
    full = np.ones((5, 5), bool)
    np.testing.assert_array_equal(
        mask_to_boundary(full),
        pic("""
            #####
            #...#
            #...#
            #...#
            #####
        """),
    )
    left = pic("""
        ###...
        ###...
        ###...
        ###...
        ###...
    """)
    np.testing.assert_array_equal(
        mask_to_boundary(left),
        pic("""
            ###...
            #.#...
            #.#...
            #.#...
            ###...
        """),
    )


def test_boundary_kernel_is_a_square_and_iterations_widen_it():
    # A hole in the middle: the 3x3 square kernel erodes its 8 neighbours, diagonals included.
    m = np.ones((11, 11), bool)
    m[5, 5] = False
    b = mask_to_boundary(m)  # d = 1
    expected = np.zeros((11, 11), bool)
    expected[0, :] = expected[-1, :] = expected[:, 0] = expected[:, -1] = True
    expected[4:7, 4:7] = True
    expected[5, 5] = False
    np.testing.assert_array_equal(b, expected)
    assert b.sum() == 40 + 8
    # d = 2 on a full 9x9 (0.16 * 12.73 = 2.04): everything within 2 px of the border.
    b2 = mask_to_boundary(np.ones((9, 9), bool), 0.16)
    expected2 = np.ones((9, 9), bool)
    expected2[2:7, 2:7] = False
    np.testing.assert_array_equal(b2, expected2)


def test_boundary_iou_hand_case():
    gt = pic("""
        .......
        .#####.
        .#####.
        .#####.
        .#####.
        .#####.
        .......
    """)
    pred = np.roll(gt, 1, axis=1)  # shifted right by one: now touches the right border
    # Rings of 16 px each; they share the top and bottom rows over columns 2..5 = 8 px.
    assert boundary_iou(pred, gt) == pytest.approx(float(Fraction(8, 16 + 16 - 8)))
    # Areas 25 each, overlap 5 x 4 = 20 -> 20 / 30.
    assert mask_iou(pred, gt) == pytest.approx(2 / 3)
    assert boundary_iou(gt, gt) == 1.0


# ---------------------------------------------------------------------------------- empty masks
def test_empty_masks_rule():
    empty = np.zeros((6, 6), bool)
    some = np.zeros((6, 6), bool)
    some[2:4, 2:4] = True
    assert mask_iou(empty, empty) == 1.0 and boundary_iou(empty, empty) == 1.0
    assert mask_iou(empty, empty, both_empty=0.0) == 0.0
    assert boundary_iou(empty, empty, both_empty=0.5) == 0.5
    for a, b in ((empty, some), (some, empty)):
        assert mask_iou(a, b) == 0.0 and boundary_iou(a, b) == 0.0
    assert not mask_to_boundary(empty).any()
    s = score_view(empty, empty, obj="x", view="v")
    assert (s.iou, s.biou, s.gt_empty, s.pred_empty, s.pred_missing) == (1.0, 1.0, True, True, False)
    s = score_view(None, some, obj="x", view="v")
    assert (s.iou, s.biou, s.gt_empty, s.pred_empty, s.pred_missing) == (0.0, 0.0, False, True, True)


# ------------------------------------------------------------------- cross-check vs GG's own code
def _gg_reference(gt: np.ndarray, pred: np.ndarray, ratio: float = 0.02) -> tuple[float, float]:
    """GG's evaluator restated literally: PIL nearest resize, > 128, cv2 padded erosion, 3x3, iterations."""
    cv2 = pytest.importorskip("cv2")
    if pred.shape != gt.shape:
        pred = np.array(Image.fromarray(pred).resize((gt.shape[1], gt.shape[0]), resample=Image.NEAREST))
    g, p = (gt > 128).astype(np.uint8), (pred > 128).astype(np.uint8)
    iou = np.logical_and(g, p).sum() / np.logical_or(g, p).sum()

    def boundary(mask: np.ndarray) -> np.ndarray:
        h, w = mask.shape
        d = max(1, int(round(ratio * np.sqrt(h**2 + w**2))))
        padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        eroded = cv2.erode(padded, np.ones((3, 3), np.uint8), iterations=d)[1 : h + 1, 1 : w + 1]
        return mask - eroded

    bg, bp = boundary(g), boundary(p)
    biou = ((bg * bp) > 0).sum() / ((bg + bp) > 0).sum()
    return float(iou), float(biou)


def _random_grey_mask(g: np.random.Generator, h: int, w: int) -> np.ndarray:
    """uint8 grey mask made of a few rectangles and discs (some cut by the border) plus grey noise."""
    m = np.zeros((h, w), bool)
    yy, xx = np.mgrid[:h, :w]
    for _ in range(int(g.integers(1, 4))):
        cy, cx = g.uniform(-0.2, 1.2, 2) * (h, w)
        r = g.uniform(0.1, 0.5) * min(h, w)
        if g.random() < 0.5:
            m |= (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
        else:
            m |= (np.abs(yy - cy) < r) & (np.abs(xx - cx) < r * g.uniform(0.5, 2))
    m ^= g.random((h, w)) < 0.02  # speckles: holes and islands
    grey = np.where(m, g.integers(129, 256, (h, w)), g.integers(0, 129, (h, w)))
    return grey.astype(np.uint8)


def test_matches_gg_evaluator_on_random_masks():
    g = np.random.default_rng(7)
    compared = 0
    for trial in range(60):
        h, w = (int(v) for v in g.integers(8, 160, 2))
        gt = _random_grey_mask(g, h, w)
        if trial % 3 == 0:  # different prediction size: exercises the nearest resize
            ph, pw = (int(v) for v in g.integers(5, 200, 2))
        else:
            ph, pw = h, w
        pred = _random_grey_mask(g, ph, pw)
        ratio = [0.02, 0.05, 0.1][trial % 3]
        if not (gt > 128).any() and not (pred > 128).any():
            continue
        ref_iou, ref_biou = _gg_reference(gt, pred, ratio)
        assert mask_iou(pred, gt) == pytest.approx(ref_iou, abs=1e-12)
        assert boundary_iou(pred, gt, dilation_ratio=ratio) == pytest.approx(ref_biou, abs=1e-12)
        gb = binarize(gt)
        cv2 = pytest.importorskip("cv2")
        d = boundary_width(h, w, ratio)
        padded = cv2.copyMakeBorder(gb.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        eroded = cv2.erode(padded, np.ones((3, 3), np.uint8), iterations=d)[1 : h + 1, 1 : w + 1]
        np.testing.assert_array_equal(mask_to_boundary(gb, ratio), gb & (eroded == 0))
        compared += 1
    assert compared >= 50


# ------------------------------------------------------------------------------- records, tables
def _square(h: int, w: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_score_views_and_aggregate_average_per_object_then_over_objects(tmp_path):
    gt_a1 = _square(8, 8, 0, 4, 0, 4)
    gt_a2 = _square(8, 8, 2, 6, 2, 6)
    gt_b = _square(8, 8, 4, 8, 4, 8)
    write_mask(tmp_path / "gt_b.png", gt_b)
    gts = {("v1", "apple"): gt_a1, ("v2", "apple"): gt_a2, ("v1", "bowl"): tmp_path / "gt_b.png"}
    preds = {
        ("v1", "apple"): gt_a1,  # IoU 1
        ("v2", "apple"): _square(8, 8, 2, 6, 2, 4),  # 8 of 16 -> 0.5
        ("v1", "bowl"): None,  # missing
        ("v9", "ghost"): gt_b,  # no ground truth: ignored
    }
    recs = score_views(preds, gts)
    assert [(r.view, r.object) for r in recs] == [("v1", "apple"), ("v2", "apple"), ("v1", "bowl")]
    assert [r.iou for r in recs] == [1.0, 0.5, 0.0]
    assert recs[2].pred_missing and recs[2].pred_empty and not recs[2].gt_empty
    table = aggregate(recs)
    assert table.object("apple").miou == pytest.approx(0.75)
    assert table.object("apple").n_views == 2
    assert table.object("bowl").miou == 0.0
    # Mean over objects of per-object means (0.375), not over records (0.5).
    assert table.miou == pytest.approx(0.375)
    expected_biou_a2 = boundary_iou(preds[("v2", "apple")], gt_a2)
    assert table.mbiou == pytest.approx(((1.0 + expected_biou_a2) / 2 + 0.0) / 2)
    assert table.n_views == 3

    skipped = score_views(preds, gts, missing="skip")
    assert [(r.view, r.object) for r in skipped] == [("v1", "apple"), ("v2", "apple")]
    with pytest.raises(ConfigError, match="bowl"):
        score_views(preds, gts, missing="error")
    with pytest.raises(ConfigError):
        score_views(preds, gts, missing="drop")  # type: ignore[arg-type]

    cfg = MetricConfig(dilation_ratio=0.3)
    wide = score_views(preds, gts, config=cfg)
    assert wide[1].biou == pytest.approx(boundary_iou(preds[("v2", "apple")], gt_a2, dilation_ratio=0.3))
    assert wide[1].biou != pytest.approx(recs[1].biou)


def test_aggregate_skip_empty_gt_and_no_records():
    recs = [
        ViewScore("a", "v1", 0.5, 0.25),
        ViewScore("a", "v2", 1.0, 1.0, gt_empty=True, pred_empty=True),
        ViewScore("b", "v1", 1.0, 1.0, gt_empty=True, pred_empty=True),
    ]
    full = aggregate(recs)
    assert full.miou == pytest.approx((0.75 + 1.0) / 2)
    kept = aggregate(recs, skip_empty_gt=True)
    assert [o.object for o in kept.objects] == ["a"]
    assert (kept.miou, kept.mbiou, kept.n_views) == (0.5, 0.25, 1)
    with pytest.raises(ConfigError):
        aggregate([])
    with pytest.raises(ConfigError):
        aggregate(recs[1:], skip_empty_gt=True)


def test_eval_table_json_and_markdown(tmp_path):
    recs = [ViewScore("green apple", "v1", 0.5, 0.25), ViewScore("mug|cup", "v1", 1.0, 0.75)]
    table = aggregate(recs)
    text = table.to_json(tmp_path / "out" / "table.json")
    assert (tmp_path / "out" / "table.json").read_text() == text
    data = json.loads(text)
    assert data["miou"] == pytest.approx(0.75) and data["mbiou"] == pytest.approx(0.5)
    assert data["n_objects"] == 2 and data["n_views"] == 2
    assert data["objects"][0] == {"object": "green apple", "miou": 0.5, "mbiou": 0.25, "n_views": 1}
    assert EvalTable.from_dict(data) == table
    md = table.to_markdown()
    lines = md.strip().splitlines()
    assert lines[0] == "| object | views | mIoU | mBIoU |"
    assert lines[2] == "| green apple | 1 | 50.0 | 25.0 |"
    assert lines[3] == "| mug\\|cup | 1 | 100.0 | 75.0 |"
    assert lines[4] == "| **mean** | 2 | **75.0** | **50.0** |"
    assert "| 50.00 |" in table.to_markdown(digits=2)


def _save_grey(path, grey: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grey).save(path)


def test_folder_evaluation_matches_gg_script_end_to_end(tmp_path):
    """GG's script over gt/ and pred/ folders (missing predictions skipped) == mask_folder + score_views."""
    from realm.eval import mask_folder

    g = np.random.default_rng(11)
    views, objects = ["frame_00001", "frame_00002", "frame_00003"], ["green apple", "old camera", "mug"]
    expected: dict[str, list[tuple[float, float]]] = {}
    for vi, view in enumerate(views):
        for oi, obj in enumerate(objects):
            gt = _random_grey_mask(g, 48, 64)
            while not (gt > 128).any():
                gt = _random_grey_mask(g, 48, 64)
            Image.fromarray(gt).save(
                (tmp_path / "gt" / view).mkdir(parents=True, exist_ok=True)
                or tmp_path / "gt" / view / f"{obj}.png"
            )
            if (vi, oi) == (1, 2):
                continue  # no prediction: GG skips it
            pred = _random_grey_mask(g, 24, 32) if oi == 1 else _random_grey_mask(g, 48, 64)
            _save_grey(tmp_path / "pred" / view / f"{obj}.png", pred)
            expected.setdefault(obj, []).append(_gg_reference(gt, pred))
    table = aggregate(
        score_views(mask_folder(tmp_path / "pred"), mask_folder(tmp_path / "gt"), missing="skip")
    )
    per_class = {k: (np.mean([a for a, _ in v]), np.mean([b for _, b in v])) for k, v in expected.items()}
    assert {o.object for o in table.objects} == set(objects)
    for o in table.objects:
        assert (o.miou, o.mbiou) == pytest.approx(per_class[o.object], abs=1e-12)
    assert table.object("mug").n_views == 2
    assert table.miou == pytest.approx(np.mean([v[0] for v in per_class.values()]), abs=1e-12)
    assert table.mbiou == pytest.approx(np.mean([v[1] for v in per_class.values()]), abs=1e-12)
