"""Simulated instance masks: error rates, id shuffling, dropping, determinism (hand-made GT maps)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from realm.errors import ConfigError
from realm.models._types import InstanceMasks
from realm.sim._masks import (
    SimMaskConfig,
    SimulatedMaskSource,
    adjacent_pairs,
    simulate_instance_masks,
    simulate_instance_masks_with_log,
)

H, W = 120, 160
CLEAN = SimMaskConfig(merge_rate=0.0, split_rate=0.0, boundary_px_min=0, boundary_px_max=0, min_region_px=0)


def tiled_grid(rows: int = 4, cols: int = 5, gap: int = 0) -> np.ndarray:
    """(H, W) map of rows*cols rectangles with ids 1.. (row major); ``gap`` px of 0 between cells."""
    gt = np.zeros((H, W), np.int32)
    ch, cw = H // rows, W // cols
    for r in range(rows):
        for c in range(cols):
            gt[r * ch + gap : (r + 1) * ch - gap, c * cw + gap : (c + 1) * cw - gap] = r * cols + c + 1
    return gt


def majority_label(out: np.ndarray, gt: np.ndarray, i: int) -> int:
    """The non-zero output id covering most of GT instance ``i`` (0 if it vanished)."""
    vals, counts = np.unique(out[(gt == i) & (out > 0)], return_counts=True)
    return int(vals[np.argmax(counts)]) if len(vals) else 0


def test_adjacent_pairs_of_grid():
    gt = tiled_grid(2, 3)
    assert adjacent_pairs(gt) == [(1, 2), (1, 4), (2, 3), (2, 5), (3, 6), (4, 5), (5, 6)]
    assert adjacent_pairs(tiled_grid(2, 3, gap=2)) == []


def test_clean_config_is_a_relabelling_with_shuffled_compact_ids():
    gt = tiled_grid()
    identical = 0
    for v in range(20):
        out = simulate_instance_masks(gt, seed=0, view_key=f"view{v}", cfg=CLEAN)
        assert out.dtype == np.int32 and out.shape == gt.shape
        assert sorted(np.unique(out).tolist()) == list(range(1, 21))
        # a bijection between GT ids and output ids, pixel for pixel
        pairs = np.unique(np.stack([gt.ravel(), out.ravel()], 1), axis=0)
        assert len(pairs) == 20
        identical += int(np.array_equal(out, gt))
    assert identical == 0


def test_deterministic_per_seed_and_view():
    gt = tiled_grid()
    a = simulate_instance_masks(gt, seed=3, view_key="cam_007")
    b = simulate_instance_masks(gt.copy(), seed=3, view_key="cam_007")
    np.testing.assert_array_equal(a, b)
    others = [simulate_instance_masks(gt, seed=s, view_key=k) for s, k in [(4, "cam_007"), (3, "cam_008")]]
    assert all(not np.array_equal(a, o) for o in others)


def test_merges_happen_at_the_configured_rate_and_follow_the_log():
    gt = tiled_grid()
    cfg = SimMaskConfig(merge_rate=0.1, split_rate=0.0, boundary_px_min=0, boundary_px_max=0)
    n_pairs = n_merged = 0
    for v in range(200):
        out, log = simulate_instance_masks_with_log(gt, seed=1, view_key=f"v{v}", cfg=cfg)
        assert len(log.adjacent_pairs) == 31  # 4x5 grid: 4*4 horizontal + 3*5 vertical
        n_pairs += len(log.adjacent_pairs)
        n_merged += len(log.merged_pairs)
        # Output agrees with the drawn merges: same label iff connected through merged pairs.
        lab = {i: majority_label(out, gt, i) for i in range(1, 21)}
        comp = np.arange(21)
        for a, b in log.merged_pairs:
            comp[comp == comp[b]] = comp[a]
        for a in range(1, 21):
            for b in range(a + 1, 21):
                assert (lab[a] == lab[b]) == (comp[a] == comp[b]), (v, a, b)
    assert abs(n_merged / n_pairs - 0.1) < 0.02, n_merged / n_pairs


def test_large_instances_split_at_the_configured_rate_along_a_line():
    gt = tiled_grid()
    yy, xx = np.mgrid[:H, :W]
    gt[(yy - 60) ** 2 + (xx - 80) ** 2 <= 8**2] = 21  # small disc (~200 px) below the split threshold
    cfg = SimMaskConfig(
        merge_rate=0.0, split_rate=0.1, split_min_area_px=400, boundary_px_min=0, boundary_px_max=0
    )
    n_big = n_split = 0
    for v in range(200):
        out = simulate_instance_masks(gt, seed=2, view_key=f"v{v}", cfg=cfg)
        for i in range(1, 22):
            assert (out[gt == i] == 0).sum() < cfg.min_region_px  # only fragments cut off by the disc
            vals, counts = np.unique(out[(gt == i) & (out > 0)], return_counts=True)
            if i == 21:
                assert len(vals) == 1, "instances below split_min_area_px must never split"
                continue
            n_big += 1
            assert len(vals) <= 2
            if len(vals) == 2:
                n_split += 1
                # a line through the centroid of a convex region leaves >= 4/9 of it on each side
                assert counts.min() / counts.sum() > 0.4, counts
                # the halves are separated by a straight line through the centroid (some angle fits)
                ys, xs = np.nonzero(gt == i)
                ys, xs = ys[out[ys, xs] > 0], xs[out[ys, xs] > 0]
                side = out[ys, xs] == vals[0]
                dx, dy = xs - xs.mean(), ys - ys.mean()
                th = np.linspace(0, np.pi, 360, endpoint=False)[:, None]
                agree = ((dx * np.cos(th) + dy * np.sin(th)) > 0) == side
                assert np.max(np.maximum(agree.mean(1), 1 - agree.mean(1))) > 0.99
    assert abs(n_split / n_big - 0.1) < 0.02, n_split / n_big


def test_boundaries_move_by_1_to_3_px_per_instance():
    gt = tiled_grid(gap=6)
    cfg = SimMaskConfig(merge_rate=0.0, split_rate=0.0, boundary_px_min=1, boundary_px_max=3, min_region_px=0)
    grown = shrunk = 0
    for v in range(10):
        out = simulate_instance_masks(gt, seed=0, view_key=f"v{v}", cfg=cfg)
        for i in range(1, 21):
            m_gt = gt == i
            lab = majority_label(out, gt, i)
            m = out == lab
            assert not np.array_equal(m, m_gt)
            diff = m ^ m_gt
            # every changed pixel is within 3 px (Euclidean) of the GT boundary
            d_in = ndimage.distance_transform_edt(m_gt)
            d_out = ndimage.distance_transform_edt(~m_gt)
            assert np.all(np.where(m_gt, d_in, d_out)[diff] <= 3.0 + 1e-6)
            # the whole instance moved one way: strictly grown or strictly shrunk
            if m.sum() > m_gt.sum():
                assert not (m_gt & ~m).any()
                grown += 1
            else:
                assert not (m & ~m_gt).any()
                shrunk += 1
    assert grown > 40 and shrunk > 40, (grown, shrunk)


def test_tiny_regions_are_dropped():
    gt = np.zeros((H, W), np.int32)
    gt[10:15, 10:15] = 1  # 25 px
    gt[40:50, 40:50] = 2  # 100 px
    gt[80:85, 100:106] = 3  # 30 px: exactly the threshold, kept
    cfg = SimMaskConfig(
        merge_rate=0.0, split_rate=0.0, boundary_px_min=0, boundary_px_max=0, min_region_px=30
    )
    out, log = simulate_instance_masks_with_log(gt, seed=0, view_key="tiny", cfg=cfg)
    assert not out[gt == 1].any()
    assert (out[gt == 2] > 0).all() and (out[gt == 3] > 0).all()
    assert log.dropped_px == 25
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]


def test_default_config_keeps_most_instances_recognisable():
    gt = tiled_grid()
    for v in range(5):
        out, log = simulate_instance_masks_with_log(gt, seed=0, view_key=f"default{v}")
        m = int(out.max())
        assert sorted(np.unique(out[out > 0]).tolist()) == list(range(1, m + 1))
        assert 20 - len(log.merged_pairs) <= m <= 20 + len(log.split)
        assert 0.8 < np.mean(out > 0) < 1.0  # erosion opens gaps between cells, nothing else is lost


def test_mask_source_yields_instance_masks_per_view():
    gt_a, gt_b = tiled_grid(), tiled_grid(gap=4)
    calls = []

    def lazy() -> np.ndarray:
        calls.append(1)
        return gt_b

    src = SimulatedMaskSource({"a": gt_a, "b": lazy}, seed=5, cfg=SimMaskConfig(merge_rate=0.2))
    items = list(src)
    assert [m.view for m in items] == ["a", "b"] and len(src) == 2 and src.views == ["a", "b"]
    assert all(isinstance(m, InstanceMasks) and m.associated is False for m in items)
    cfg = SimMaskConfig(merge_rate=0.2)
    np.testing.assert_array_equal(items[0].ids, simulate_instance_masks(gt_a, seed=5, view_key="a", cfg=cfg))
    np.testing.assert_array_equal(items[1].ids, simulate_instance_masks(gt_b, seed=5, view_key="b", cfg=cfg))
    assert len(calls) == 1
    np.testing.assert_array_equal(list(src)[1].ids, items[1].ids)  # same masks on every pass


@pytest.mark.parametrize(
    "kw", [{"merge_rate": 1.5}, {"split_rate": -0.1}, {"boundary_px_min": 3, "boundary_px_max": 1}]
)
def test_bad_config_raises(kw):
    with pytest.raises(ConfigError):
        SimMaskConfig(**kw)


def test_bad_gt_raises():
    with pytest.raises(ConfigError):
        simulate_instance_masks(np.zeros((4, 4, 3), np.int32), seed=0, view_key="x")


def test_mask_source_spec_sets_error_model_fields(tmp_path):
    """``--masks sim:seed=S,KEY=VALUE``: any SimMaskConfig field, recorded in the source's name."""
    from types import SimpleNamespace

    from realm._io import write_png
    from realm.field._sources import load_masks

    gt = np.zeros((H, W), np.uint16)
    gt[10:15, 10:15] = 1  # 25 px: under the default min_region_px (30)
    gt[40:80, 40:90] = 2
    (tmp_path / "gt_ids").mkdir()
    write_png(tmp_path / "gt_ids" / "v0.png", gt)
    cams = SimpleNamespace(names=["v0.png"])
    exact = "sim:seed=3,merge_rate=0,split_rate=0,boundary_px_min=0,boundary_px_max=0"
    plain = load_masks(exact, tmp_path, cams, progress=False)
    small = load_masks(exact + ",min_region_px=8", tmp_path, cams, progress=False)
    assert not plain.masks[0].ids[gt == 1].any() and (plain.masks[0].ids[gt == 2] > 0).all()
    assert (small.masks[0].ids[gt == 1] > 0).all()
    assert small.description == (
        "simulated-masks(seed=3,merge_rate=0.0,split_rate=0.0,boundary_px_min=0,boundary_px_max=0,min_region_px=8)"
    )
    assert load_masks("sim:seed=3", tmp_path, cams, progress=False).description == "simulated-masks(seed=3)"
    with pytest.raises(ConfigError, match="unknown key 'min_area'.*min_region_px"):
        load_masks("sim:min_area=8", tmp_path, cams, progress=False)
