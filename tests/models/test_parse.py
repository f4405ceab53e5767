"""Reply parser: a corpus of real-world-style replies with expected outcomes, plus fuzzing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from realm.models._frames import BoxFrame, model_input_size, to_model_frame
from realm.models._parse import parse_grounding
from realm.models._prompt import box_key

REPLIES = Path(__file__).resolve().parent / "replies"
MANIFEST = json.loads((REPLIES / "manifest.json").read_text(encoding="utf-8"))


def test_corpus_is_large_and_complete():
    assert len(MANIFEST) >= 40
    files = {p.name for p in REPLIES.glob("*.txt")}
    assert files == {case["file"] for case in MANIFEST}
    assert sum(c["found"] for c in MANIFEST) >= 20 and sum(not c["found"] for c in MANIFEST) >= 15


@pytest.mark.parametrize("case", MANIFEST, ids=[c["file"][:-4] for c in MANIFEST])
def test_corpus_reply(case):
    text = (REPLIES / case["file"]).read_text(encoding="utf-8")
    g = parse_grounding(
        text, frame=case["frame"], orig_wh=tuple(case["orig_wh"]), input_wh=tuple(case["input_wh"])
    )
    assert g.raw_text == text
    assert g.found is case["found"], (g.error, g.extra)
    if case["found"]:
        assert g.error is None
        assert g.box_xyxy == pytest.approx(case["box"], abs=1e-6)
    else:
        assert g.box_xyxy is None
        if case.get("error") is None:
            assert g.error is None, g.error
        else:
            assert g.error is not None and case["error"] in g.error, g.error
    for key in ("label", "category", "explanation"):
        if key in case:
            assert getattr(g, key) == case[key]
    if "others" in case:
        assert len(g.extra.get("others", [])) == case["others"]
    for flag in case.get("flags", []):
        assert g.extra.get(flag) is True, (flag, g.extra)
    if "format" in case:
        assert case["format"] in g.extra["format"], g.extra
    if case.get("ignored_box"):
        assert "ignored_box" in g.extra


def test_others_hold_original_pixel_boxes():
    text = (
        '[{"bbox_2d": [10, 20, 110, 220], "label": "mug"}, {"bbox_2d": [200, 40, 300, 140], "label": "cup"}]'
    )
    g = parse_grounding(text, frame="qwen2.5", orig_wh=(1120, 840), input_wh=(560, 420))
    assert g.extra["others"] == [{"box_xyxy": [400.0, 80.0, 600.0, 280.0], "label": "cup"}]


def test_thin_box_threshold():
    text = '{"bbox_2d": [100, 100, 100.5, 200]}'
    kw = dict(frame="pixels", orig_wh=(640, 480), input_wh=(640, 480))
    assert parse_grounding(text, **kw).error == "box thinner than 1 px inside the image"
    assert parse_grounding(text, **kw, min_side_px=0.1).box_xyxy == (100.0, 100.0, 100.5, 200.0)


def test_non_string_inputs_never_raise():
    kw = dict(frame="pixels", orig_wh=(64, 48), input_wh=(64, 48))
    assert parse_grounding(None, **kw).error == "empty reply"
    assert parse_grounding(b"\xff\xfe", **kw).found is False
    assert parse_grounding(12, **kw).found is False


@st.composite
def framed_reply(draw):
    """A well-formed reply in some frame, with the original box it encodes."""
    frame = draw(st.sampled_from(list(BoxFrame)))
    w, h = draw(st.integers(16, 2000)), draw(st.integers(16, 2000))
    input_wh = model_input_size((w, h), frame)
    x0, y0 = draw(st.floats(0, w * 0.8)), draw(st.floats(0, h * 0.8))
    x1, y1 = draw(st.floats(x0 + w * 0.1, w)), draw(st.floats(y0 + h * 0.1, h))
    vals = to_model_frame((x0, y0, x1, y1), frame, (w, h), input_wh)
    vals = [round(v, 4) for v in vals] if frame is BoxFrame.NORM1 else [round(v) for v in vals]
    wrap = draw(st.sampled_from(["plain", "fence", "prose", "list", "python"]))
    obj = {box_key(frame): vals, "label": "thing"}
    body = json.dumps(obj)
    text = {
        "plain": body,
        "fence": f"```json\n{body}\n```",
        "prose": f"Sure, here it is: {body} Let me know.",
        "list": json.dumps([obj, {box_key(frame): vals, "label": "other"}]),
        "python": repr(obj),
    }[wrap]
    return text, frame, (w, h), input_wh, (x0, y0, x1, y1)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(framed_reply())
def test_well_formed_replies_round_trip(arg):
    text, frame, wh, input_wh, box = arg
    g = parse_grounding(text, frame=frame, orig_wh=wh, input_wh=input_wh)
    assert g.found and g.error is None, (text, g.error)
    # integer model values err by half a model unit: <= 0.5 px of the input or 0.5/1000 of a side
    tol = max(wh[0] / input_wh[0], wh[1] / input_wh[1], max(wh) / 1000) * 0.5 + 1e-6
    assert all(abs(a - b) <= tol for a, b in zip(g.box_xyxy, box, strict=True)), (g.box_xyxy, box, tol)


def _check_invariants(g, wh):
    assert isinstance(g.found, bool)
    if g.found:
        x0, y0, x1, y1 = g.box_xyxy
        assert all(math.isfinite(v) for v in g.box_xyxy)
        assert 0 <= x0 < x1 <= wh[0] and 0 <= y0 < y1 <= wh[1]
        assert g.error is None
    else:
        assert g.box_xyxy is None


@settings(max_examples=400, deadline=None)
@given(st.text(max_size=300), st.sampled_from(list(BoxFrame)))
def test_fuzz_arbitrary_text_never_raises(text, frame):
    g = parse_grounding(text, frame=frame, orig_wh=(320, 240), input_wh=(320, 240))
    assert g.raw_text == text
    assert not (g.error or "").startswith("parser failure"), g.error
    _check_invariants(g, (320, 240))


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers(-5000, 5000) | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=6)
        | st.dictionaries(
            st.sampled_from(
                ["bbox_2d", "box", "bbox", "label", "found", "objects", "x1", "y1", "x2", "y2", "score"]
            ),
            inner,
            max_size=6,
        )
    ),
    max_leaves=20,
)


@settings(max_examples=400, deadline=None)
@given(json_values, st.integers(0, 400), st.sampled_from(["json", "python", "fence"]))
def test_fuzz_json_like_and_truncated_never_raise(value, cut, style):
    body = repr(value) if style == "python" else json.dumps(value)
    text = f"```json\n{body}\n```" if style == "fence" else body
    for t in (text, text[:cut]):
        g = parse_grounding(t, frame="norm1000", orig_wh=(500, 400), input_wh=(500, 400))
        assert not (g.error or "").startswith("parser failure"), g.error
        _check_invariants(g, (500, 400))


def test_pathological_inputs_are_fast_and_safe():
    import time

    kw = dict(frame="pixels", orig_wh=(64, 48), input_wh=(64, 48))
    texts = ["[" * 5000, "{" * 5000 + '"a": 1', "(" * 5000, '{"a": "' + "x" * 100_000, "[1," * 20_000]
    texts += ["'" * 10_000, "[" * 31 + "x" * 30_000, "[1, 2, " * 20_000, "<box>" * 10_000, "```" * 10_000]
    for text in texts:
        t0 = time.perf_counter()
        g = parse_grounding(text, **kw)
        assert time.perf_counter() - t0 < 1.0, text[:20]
        assert g.found is False and not g.error.startswith("parser failure"), g.error
