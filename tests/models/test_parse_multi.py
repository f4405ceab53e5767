"""Multi-target reply parser: every corpus reply, read for all its boxes (or none), plus fuzzing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from realm.models._frames import BoxFrame, model_input_size, to_model_frame
from realm.models._parse import parse_grounding, parse_multi_grounding
from realm.models._prompt import box_key
from realm.models._types import GroundedBox, Grounding, MultiGrounding

REPLIES = Path(__file__).resolve().parent / "replies"
MANIFEST = json.loads((REPLIES / "manifest.json").read_text(encoding="utf-8"))


def _kw(case):
    return dict(frame=case["frame"], orig_wh=tuple(case["orig_wh"]), input_wh=tuple(case["input_wh"]))


def test_corpus_has_multi_and_empty_replies_in_every_frame():
    multi = [c for c in MANIFEST if "multi" in c]
    for frame in BoxFrame:
        in_frame = [c["multi"] for c in multi if c["frame"] == frame.value]
        assert any(len(m.get("boxes", [])) >= 2 for m in in_frame), frame
        assert any(m.get("absent") for m in in_frame), frame


@pytest.mark.parametrize("case", MANIFEST, ids=[c["file"][:-4] for c in MANIFEST])
def test_corpus_reply_multi(case):
    text = (REPLIES / case["file"]).read_text(encoding="utf-8")
    m = parse_multi_grounding(text, **_kw(case))
    single = parse_grounding(text, **_kw(case))
    assert m.raw_text == text
    want = case.get("multi")
    if want is None:  # a single-object reply: the same answer, all of its boxes
        if case["found"]:
            want = {"first": case["box"], "n": 1 + case.get("others", 0)}
        elif case.get("error") is None:
            want = {"absent": True}
        else:
            want = {"error": case["error"]}
    boxes = [list(b.box_xyxy) for b in m.boxes]
    if "boxes" in want:
        assert len(boxes) == len(want["boxes"]), boxes
        for got, exp in zip(boxes, want["boxes"], strict=True):
            assert got == pytest.approx(exp, abs=1e-6)
    if "first" in want:
        assert len(boxes) == want["n"] and boxes[0] == pytest.approx(want["first"], abs=1e-6), boxes
    if boxes:
        assert m.error is None and not m.absent and m.found
        # the first box is the one the single-object parser picks
        assert single.found and list(single.box_xyxy) == pytest.approx(boxes[0], abs=1e-9)
    else:
        assert m.absent is bool(want.get("absent")), (m.error, m.extra)
        if want.get("error"):
            assert m.error is not None and want["error"] in m.error, m.error
        else:
            assert m.error is None, m.error
    if "labels" in want:
        assert [b.label for b in m.boxes] == want["labels"]
    if "explanation" in want:
        assert m.explanation == want["explanation"]
    if "duplicates" in want:
        assert m.extra["duplicates"] == want["duplicates"]
    for r in want.get("rejected", []):
        assert any(r in e for e in m.extra["rejected"]), m.extra
    assert m.extra["frame"] == case["frame"]


def test_first_and_from_grounding_round_trip():
    text = (
        '{"objects": [{"bbox_2d": [10, 20, 30, 40], "label": "cup", "category": "cup", "explanation": "e"}]}'
    )
    m = parse_multi_grounding(text, frame="pixels", orig_wh=(64, 48), input_wh=(64, 48))
    g = m.first()
    assert (g.found, g.box_xyxy, g.label, g.category, g.explanation) == (
        True,
        (10, 20, 30, 40),
        "cup",
        "cup",
        "e",
    )
    back = MultiGrounding.from_grounding(g)
    assert [b.box_xyxy for b in back.boxes] == [(10, 20, 30, 40)] and not back.absent
    absent = MultiGrounding.from_grounding(Grounding(found=False, box_xyxy=None, explanation="none"))
    assert absent.absent and absent.explanation == "none" and not absent.found
    failed = MultiGrounding.from_grounding(Grounding(found=False, box_xyxy=None, error="timeout"))
    assert not failed.absent and failed.error == "timeout"
    assert MultiGrounding((), absent=True).first().found is False
    with pytest.raises(AssertionError):
        MultiGrounding((GroundedBox((0, 0, 1, 1)),), absent=True)
    with pytest.raises(AssertionError):
        MultiGrounding((), absent=True, error="timeout")


@st.composite
def framed_multi_reply(draw):
    """A well-formed multi-target reply in some frame, with the original boxes it encodes."""
    frame = draw(st.sampled_from(list(BoxFrame)))
    w, h = draw(st.integers(16, 2000)), draw(st.integers(16, 2000))
    input_wh = model_input_size((w, h), frame)
    n = draw(st.integers(0, 4))
    boxes, items = [], []
    for k in range(n):  # disjoint vertical strips: never repeats of each other
        x0 = w * k / 4
        x1 = x0 + w / 4 * draw(st.floats(0.5, 1.0))
        y0 = draw(st.floats(0, h * 0.5))
        y1 = draw(st.floats(y0 + h * 0.2, h))
        vals = to_model_frame((x0, y0, x1, y1), frame, (w, h), input_wh)
        vals = [round(v, 4) for v in vals] if frame is BoxFrame.NORM1 else [round(v) for v in vals]
        boxes.append((x0, y0, x1, y1))
        items.append({box_key(frame): vals, "label": f"thing {k}"})
    wrap = draw(st.sampled_from(["objects", "list", "fence"]))
    body = json.dumps({"objects": items, "explanation": "ok"})
    text = {"objects": body, "list": json.dumps(items), "fence": f"```json\n{body}\n```"}[wrap]
    return text, frame, (w, h), input_wh, boxes


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(framed_multi_reply())
def test_well_formed_multi_replies_round_trip(arg):
    text, frame, wh, input_wh, boxes = arg
    m = parse_multi_grounding(text, frame=frame, orig_wh=wh, input_wh=input_wh)
    assert m.error is None, (text, m.error)
    assert m.absent is (not boxes) and len(m.boxes) == len(boxes)
    tol = max(wh[0] / input_wh[0], wh[1] / input_wh[1], max(wh) / 1000) * 0.5 + 1e-6
    for got, exp in zip(m.boxes, boxes, strict=True):
        assert all(abs(a - b) <= tol for a, b in zip(got.box_xyxy, exp, strict=True)), (got, exp, tol)
    assert [b.label for b in m.boxes] == [f"thing {k}" for k in range(len(boxes))]


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300), st.sampled_from(list(BoxFrame)))
def test_fuzz_multi_never_raises(text, frame):
    m = parse_multi_grounding(text, frame=frame, orig_wh=(320, 240), input_wh=(320, 240))
    assert not (m.error or "").startswith("parser failure"), m.error
    assert sum([bool(m.boxes), m.absent, m.error is not None]) == 1
    for b in m.boxes:
        x0, y0, x1, y1 = b.box_xyxy
        assert all(math.isfinite(v) for v in b.box_xyxy) and 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 240


def test_pathological_inputs_are_fast_and_safe_for_multi():
    import time

    kw = dict(frame="pixels", orig_wh=(64, 48), input_wh=(64, 48))
    texts = ["[" * 5000, "{" * 5000 + '"a": 1', '{"a": "' + "x" * 100_000, "[1," * 20_000, "<box>" * 10_000]
    texts += [
        '{"bbox": [1, 2, 30, 40]} ' * 5000,
        '{"objects": [' + '{"bbox_2d": [1, 2, 30, 40]},' * 3000 + "]}",
    ]
    for text in texts:
        t0 = time.perf_counter()
        m = parse_multi_grounding(text, **kw)
        assert time.perf_counter() - t0 < 2.0, text[:20]
        assert not (m.error or "").startswith("parser failure"), m.error
        assert len(m.boxes) <= 64
