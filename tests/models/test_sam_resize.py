"""ResizeLongestSide: SAM's original <-> model-input frame map."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from realm.errors import ConfigError
from realm.models._resize import IMAGENET_MEAN, IMAGENET_STD, ResizeLongestSide

sizes = st.tuples(st.integers(1, 3000), st.integers(1, 3000))


@settings(max_examples=200, deadline=None)
@given(hw=sizes, t=st.sampled_from([64, 256, 1024]))
def test_resized_size_keeps_longest_side_and_aspect(hw, t):
    tr = ResizeLongestSide(hw, t)
    rh, rw = tr.resized_hw
    assert max(rh, rw) == t
    assert 1 <= min(rh, rw) <= t
    assert tr.input_hw == (t, t)
    # aspect ratio kept up to the rounding of the short side (half a pixel, or the 1-pixel floor)
    h, w = hw
    if h >= w:
        assert abs(rw - w * t / h) <= 0.5 + 1e-9 or rw == 1
    else:
        assert abs(rh - h * t / w) <= 0.5 + 1e-9 or rh == 1


def test_resized_size_matches_segment_anything_rounding():
    # segment-anything: scale = 1024 / max(h, w); new = int(old * scale + 0.5)
    assert ResizeLongestSide((480, 640)).resized_hw == (768, 1024)
    assert ResizeLongestSide((1000, 333)).resized_hw == (1024, 341)
    assert ResizeLongestSide((333, 1000)).resized_hw == (341, 1024)
    assert ResizeLongestSide((481, 640)).resized_hw == (770, 1024)  # 769.6 -> 770
    assert ResizeLongestSide((480, 640), preserve_aspect=False).resized_hw == (1024, 1024)


@settings(max_examples=200, deadline=None)
@given(
    hw=sizes,
    t=st.sampled_from([64, 1024]),
    keep=st.booleans(),
    pts=st.lists(st.tuples(st.floats(-50, 3050), st.floats(-50, 3050)), min_size=1, max_size=8),
)
def test_point_and_box_round_trips(hw, t, keep, pts):
    tr = ResizeLongestSide(hw, t, preserve_aspect=keep)
    xy = np.asarray(pts, dtype=np.float64)
    np.testing.assert_allclose(tr.points_to_orig(tr.points_to_input(xy)), xy, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(tr.points_to_input(tr.points_to_orig(xy)), xy, rtol=1e-9, atol=1e-7)
    boxes = np.concatenate([xy, xy[::-1] + 1.0], axis=1)  # (n, 4)
    np.testing.assert_allclose(tr.boxes_to_orig(tr.boxes_to_input(boxes)), boxes, rtol=1e-9, atol=1e-7)
    # boxes map exactly like their two corners
    corners = tr.points_to_input(boxes.reshape(-1, 2, 2)).reshape(-1, 4)
    np.testing.assert_allclose(tr.boxes_to_input(boxes), corners)


@settings(max_examples=100, deadline=None)
@given(hw=sizes, keep=st.booleans())
def test_image_corners_map_to_resized_content_corners(hw, keep):
    tr = ResizeLongestSide(hw, 1024, preserve_aspect=keep)
    h, w = hw
    rh, rw = tr.resized_hw
    box = np.array([0.0, 0.0, w, h])
    np.testing.assert_allclose(tr.boxes_to_input(box), [0.0, 0.0, rw, rh], rtol=1e-12)


def test_torch_coordinates_keep_device_and_float_dtype():
    tr = ResizeLongestSide((100, 200), 1024)
    p = torch.tensor([[10.0, 20.0]], dtype=torch.float64)
    out = tr.points_to_input(p)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    torch.testing.assert_close(out, torch.tensor([[51.2, 102.4]], dtype=torch.float64))
    out_i = tr.points_to_input(torch.tensor([[10, 20]]))
    assert out_i.dtype == torch.float32


def test_bad_inputs_raise_config_error():
    with pytest.raises(ConfigError):
        ResizeLongestSide((0, 10))
    with pytest.raises(ConfigError):
        ResizeLongestSide((10, 10), 0)
    tr = ResizeLongestSide((10, 20), 64)
    with pytest.raises(ConfigError):
        tr.points_to_input(np.zeros((3, 3)))
    with pytest.raises(ConfigError):
        tr.pixel_values(np.zeros((10, 20), np.uint8))
    with pytest.raises(ConfigError):
        tr.pixel_values(np.zeros((10, 20, 3), np.float32))
    with pytest.raises(ConfigError):
        tr.pixel_values(np.zeros((11, 20, 3), np.uint8))


def test_pixel_values_layout_normalisation_and_zero_padding():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(30, 60, 3), dtype=np.uint8)
    tr = ResizeLongestSide((30, 60), 64)
    pv = tr.pixel_values(img)
    assert pv.shape == (1, 3, 64, 64) and pv.dtype == torch.float32
    rh, rw = tr.resized_hw
    assert (rh, rw) == (32, 64)
    assert torch.all(pv[..., rh:, :] == 0)  # padding after normalisation is exactly zero
    resized = tr.resize_image(img).astype(np.float64) / 255.0
    expect = (resized - np.asarray(IMAGENET_MEAN)) / np.asarray(IMAGENET_STD)
    np.testing.assert_allclose(pv[0, :, :rh, :rw].permute(1, 2, 0).numpy(), expect, atol=1e-5)
    assert tr.pixel_values(img, dtype=torch.float16).dtype == torch.float16


def test_pixel_values_match_transformers_sam_image_processor():
    transformers = pytest.importorskip("transformers")
    proc_cls = getattr(transformers, "SamImageProcessorPil", None)
    if proc_cls is None:
        pytest.skip("this transformers has no torchvision-free SamImageProcessorPil")
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(75, 130, 3), dtype=np.uint8)
    proc = proc_cls(size={"longest_edge": 256}, pad_size={"height": 256, "width": 256})
    ref = proc(images=img, return_tensors="pt")
    tr = ResizeLongestSide((75, 130), 256)
    assert tuple(int(v) for v in ref["reshaped_input_sizes"][0]) == tr.resized_hw
    torch.testing.assert_close(tr.pixel_values(img), ref["pixel_values"].float(), atol=1e-5, rtol=0)


def test_logits_to_orig_removes_padding_and_restores_size():
    tr = ResizeLongestSide((40, 100), 64)  # resized content (26, 64) in a 64x64 square
    rh, rw = tr.resized_hw
    # Logits positive exactly on the content area of the square, strongly negative in the padding.
    low = torch.full((16, 16), -10.0)
    low[: round(rh / 4), :] = 10.0
    up = tr.logits_to_orig(low[None, None])
    assert up.shape == (1, 1, 40, 100) and up.dtype == torch.float32
    # after cropping the pad away, nearly all of the original lies in the positive region
    assert (up > 0).float().mean() > 0.9
    # a constant map stays constant
    c = tr.logits_to_orig(torch.full((2, 3, 16, 16), 1.5))
    assert c.shape == (2, 3, 40, 100)
    torch.testing.assert_close(c, torch.full_like(c, 1.5))
    assert tr.logits_to_orig(torch.zeros((0, 16, 16))).shape == (0, 40, 100)


def test_logits_to_orig_locates_a_box_in_the_original_frame():
    tr = ResizeLongestSide((120, 200), 256)
    box = np.array([50.0, 30.0, 150.0, 90.0])
    bx = tr.boxes_to_input(box) / 4.0  # low-res grid is 64x64 over the 256 square
    low = torch.full((64, 64), -5.0)
    low[int(round(bx[1])) : int(round(bx[3])), int(round(bx[0])) : int(round(bx[2]))] = 5.0
    mask = (tr.logits_to_orig(low) > 0).numpy()
    ys, xs = np.nonzero(mask)
    np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], box, atol=3)
