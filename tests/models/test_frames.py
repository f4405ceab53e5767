"""Coordinate frames: smart_resize invariants, round trips for every frame, model-name defaults."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from realm.errors import ConfigError
from realm.models._frames import (
    QWEN_FACTOR,
    QWEN_MAX_PIXELS,
    BoxFrame,
    frame_for_model,
    from_model_frame,
    model_input_size,
    parse_frame,
    smart_resize,
    to_model_frame,
)


@st.composite
def image_sizes(draw, lo: int = 1, hi: int = 4000) -> tuple[int, int]:
    """(width, height) with aspect ratio <= 200."""
    w = draw(st.integers(lo, hi))
    h = draw(st.integers(max(lo, math.ceil(w / 200)), min(hi, w * 200)))
    return w, h


@st.composite
def boxes_in(draw, wh: tuple[int, int]) -> tuple[float, float, float, float]:
    w, h = wh
    x0 = draw(st.floats(0, w * 0.9, allow_nan=False))
    y0 = draw(st.floats(0, h * 0.9, allow_nan=False))
    x1 = draw(st.floats(x0 + w * 0.05, w, allow_nan=False))
    y1 = draw(st.floats(y0 + h * 0.05, h, allow_nan=False))
    return x0, y0, x1, y1


budgets = st.sampled_from(
    [(56 * 56, 28 * 28 * 1280), (4 * 28 * 28, 16384 * 28 * 28), (256 * 28 * 28, 1024 * 28 * 28)]
)


@settings(max_examples=400, deadline=None)
@given(wh=image_sizes(), budget=budgets)
def test_smart_resize_invariants(wh, budget):
    w, h = wh
    min_px, max_px = budget
    rh, rw = smart_resize(h, w, min_pixels=min_px, max_pixels=max_px)
    assert rh % QWEN_FACTOR == 0 and rw % QWEN_FACTOR == 0 and rh >= QWEN_FACTOR and rw >= QWEN_FACTOR
    assert rh * rw >= min_px
    # The budget holds unless the short side had to be clamped up to one factor (extreme elongation).
    scaled_short = min(h, w) * math.sqrt(max_px / (h * w))
    if scaled_short >= QWEN_FACTOR:
        assert rh * rw <= max_px
    # Aspect ratio kept up to rounding each side to a multiple of the factor.
    if min(rw, rh) >= 4 * QWEN_FACTOR:
        err = abs(math.log((rw / rh) / (w / h)))
        assert err <= 1.5 * QWEN_FACTOR / min(rw, rh) + 1e-9, (wh, (rw, rh), err)


def test_smart_resize_matches_transformers():
    """Same algorithm as the Qwen2-VL image processor in transformers (when it can be imported)."""
    mod = pytest.importorskip("transformers.models.qwen2_vl.image_processing_pil_qwen2_vl")
    sizes = [(640, 480), (1920, 1080), (37, 1000), (20, 20), (5000, 3000), (28, 5600), (999, 1001), (13, 7)]
    budgets = [(56 * 56, 28 * 28 * 1280), (3136, 12845056), (200704, 401408)]
    for (w, h), (mn, mx) in ((s, b) for b in budgets for s in sizes):
        ours = smart_resize(h, w, min_pixels=mn, max_pixels=mx)
        theirs = mod.smart_resize(h, w, factor=28, min_pixels=mn, max_pixels=mx)
        assert ours == tuple(theirs), ((w, h), mn, mx, ours, theirs)


def test_smart_resize_known_values_and_errors():
    # 480x640 (HxW): round(480/28)=17 -> 476, round(640/28)=23 -> 644; 476*644 = 306544 inside budget.
    assert smart_resize(480, 640) == (476, 644)
    # 1920x1080 exceeds 1003520 px: beta = sqrt(2073600/1003520) = 1.4375 -> floor(751.3/28)*28 = 728, 1316
    assert smart_resize(1080, 1920) == (728, 1316)
    with pytest.raises(ConfigError, match="elongated"):
        smart_resize(10, 2500)
    with pytest.raises(ConfigError, match="positive"):
        smart_resize(0, 10)
    with pytest.raises(ConfigError, match="budget"):
        smart_resize(100, 100, min_pixels=10, max_pixels=5)


@settings(max_examples=300, deadline=None)
@given(data=st.data(), frame=st.sampled_from(list(BoxFrame)), wh=image_sizes(lo=8, hi=3000))
def test_round_trip_every_frame(data, frame, wh):
    input_wh = model_input_size(wh, frame)
    box = data.draw(boxes_in(wh))
    vals = to_model_frame(box, frame, wh, input_wh)
    back = from_model_frame(vals, frame, wh, input_wh)
    assert back == pytest.approx(box, rel=1e-9, abs=1e-6)
    # Models write rounded numbers: integers, or 3 decimals in the 0-1 frame. The round trip then errs
    # by at most half a model unit, expressed in original pixels.
    digits = 3 if frame is BoxFrame.NORM1 else 0
    rounded = [round(v, digits) for v in vals]
    back_r = from_model_frame(rounded, frame, wh, input_wh)
    unit = 10.0**-digits
    if frame in (BoxFrame.QWEN25, BoxFrame.PIXELS):
        tol_x, tol_y = 0.5 * unit * wh[0] / input_wh[0], 0.5 * unit * wh[1] / input_wh[1]
    elif frame is BoxFrame.NORM1:
        tol_x, tol_y = 0.5 * unit * wh[0], 0.5 * unit * wh[1]
    else:
        tol_x, tol_y = 0.5 * wh[0] / 1000, 0.5 * wh[1] / 1000
    for i, (a, b) in enumerate(zip(back_r, box, strict=True)):
        tol = tol_x if i % 2 == 0 else tol_y
        assert abs(a - b) <= tol + 1e-9, (frame, wh, input_wh, box, rounded, back_r)


def test_frame_conventions_by_hand():
    orig, box = (200, 100), (20.0, 10.0, 60.0, 50.0)
    assert to_model_frame(box, "norm1000", orig, orig) == (100.0, 100.0, 300.0, 500.0)
    assert to_model_frame(box, "gemini", orig, orig) == (100.0, 100.0, 500.0, 300.0)  # ymin xmin ymax xmax
    assert to_model_frame(box, "norm1", orig, orig) == (0.1, 0.1, 0.3, 0.5)
    assert to_model_frame(box, "pixels", orig, orig) == box
    # qwen2.5: pixels of the resized input, here 400x200 -> everything doubles.
    assert to_model_frame(box, BoxFrame.QWEN25, orig, (400, 200)) == (40.0, 20.0, 120.0, 100.0)
    assert from_model_frame((100, 100, 500, 300), "gemini", orig, orig) == box


def test_model_input_size():
    assert model_input_size((640, 480), "qwen2.5") == (644, 476)
    assert model_input_size((640, 480), "pixels") == (640, 480)
    assert model_input_size((640, 480), "norm1000", max_pixels=640 * 480) == (640, 480)
    w, h = model_input_size((4000, 3000), "gemini")
    assert w * h <= QWEN_MAX_PIXELS and abs(w / h - 4 / 3) < 0.01 and w * h > 0.99 * QWEN_MAX_PIXELS


@pytest.mark.parametrize(
    ("name", "frame"),
    [
        ("Qwen/Qwen2.5-VL-7B-Instruct", BoxFrame.QWEN25),
        ("qwen2_5_vl-3b", BoxFrame.QWEN25),
        ("/models/qwen2.5-vl-72b-awq", BoxFrame.QWEN25),
        ("Qwen/Qwen2-VL-7B-Instruct", BoxFrame.NORM1000),
        ("qwen3-vl-235b-a22b-instruct", BoxFrame.NORM1000),
        ("OpenGVLab/InternVL3-8B", BoxFrame.NORM1000),
        ("gemini-2.5-flash", BoxFrame.GEMINI),
        ("models/gemini-1.5-pro", BoxFrame.GEMINI),
        ("gpt-4o", BoxFrame.PIXELS),
        ("llava-v1.6", BoxFrame.PIXELS),
    ],
)
def test_frame_for_model_defaults(name, frame):
    assert frame_for_model(name) is frame


def test_frame_override_and_errors():
    assert frame_for_model("gpt-4o", "norm1000") is BoxFrame.NORM1000
    assert frame_for_model("Qwen2.5-VL", BoxFrame.GEMINI) is BoxFrame.GEMINI
    assert parse_frame(" Qwen2.5 ") is BoxFrame.QWEN25
    with pytest.raises(ConfigError, match="'xywh'"):
        frame_for_model("gpt-4o", "xywh")
