"""Grounding prompt and response schema."""

from __future__ import annotations

import json

import pytest

from realm.models._frames import BoxFrame
from realm.models._parse import parse_grounding
from realm.models._prompt import (
    box_key,
    grounding_json_schema,
    grounding_response_format,
    grounding_system_prompt,
    grounding_user_prompt,
)


@pytest.mark.parametrize("frame", list(BoxFrame))
def test_system_prompt_states_frame_and_answers(frame):
    text = grounding_system_prompt(frame, (644, 476))
    key = box_key(frame)
    assert f'"{key}": null' in text and '"found": false' in text and '"found": true' in text
    assert "exactly one JSON object" in text and "implicit" in text
    if frame in (BoxFrame.QWEN25, BoxFrame.PIXELS):
        assert "644 pixels wide and 476 pixels high" in text
    elif frame is BoxFrame.GEMINI:
        assert "[ymin, xmin, ymax, xmax]" in text and "0-1000" in text
    elif frame is BoxFrame.NORM1000:
        assert "0-1000" in text and "[x1, y1, x2, y2]" in text
    else:
        assert "0.0 to 1.0" in text


@pytest.mark.parametrize("frame", list(BoxFrame))
def test_schema_is_strict_and_matches_the_parser(frame):
    fmt = grounding_response_format(frame)
    assert fmt["type"] == "json_schema" and fmt["json_schema"]["strict"] is True
    schema = grounding_json_schema(frame)
    assert set(schema["required"]) == set(schema["properties"]) and schema["additionalProperties"] is False
    json.dumps(fmt)  # serialisable
    # An answer shaped exactly like the schema parses; so does its not-found form.
    key = box_key(frame)
    vals = [0.1, 0.2, 0.5, 0.6] if frame is BoxFrame.NORM1 else [100, 200, 500, 600]
    answer = {"found": True, key: vals, "label": "mug", "category": "mug", "explanation": "it holds coffee"}
    g = parse_grounding(json.dumps(answer), frame=frame, orig_wh=(1000, 1000), input_wh=(1000, 1000))
    assert g.found and g.label == "mug" and g.explanation == "it holds coffee"
    none = {"found": False, key: None, "label": "", "category": "", "explanation": "nothing fits"}
    g = parse_grounding(json.dumps(none), frame=frame, orig_wh=(1000, 1000), input_wh=(1000, 1000))
    assert not g.found and g.error is None and g.explanation == "nothing fits"


def test_user_prompt_carries_query():
    assert "what would I use if the sun is glaring?" in grounding_user_prompt(
        "  what would I use if the sun is glaring? "
    )
