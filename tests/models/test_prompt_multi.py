"""Multi-target grounding prompt and response schema."""

from __future__ import annotations

import json

import pytest

from realm.models._frames import BoxFrame
from realm.models._parse import parse_multi_grounding
from realm.models._prompt import (
    box_key,
    grounding_system_prompt,
    multi_grounding_json_schema,
    multi_grounding_response_format,
    multi_grounding_system_prompt,
    multi_grounding_user_prompt,
)


@pytest.mark.parametrize("frame", list(BoxFrame))
def test_multi_prompt_asks_for_every_object_or_none(frame):
    text = multi_grounding_system_prompt(frame, (644, 476))
    key = box_key(frame)
    assert f'"{key}": ' in text and '{"objects": [], "explanation"' in text and "EVERY object" in text
    assert "implicit" in text and "best fit." in text and '"found"' not in text
    # the frame sentence is the single-object prompt's own
    frame_line = grounding_system_prompt(frame, (644, 476)).splitlines()[3]
    assert frame_line in text.splitlines()


@pytest.mark.parametrize("frame", list(BoxFrame))
def test_multi_schema_is_strict_and_matches_the_parser(frame):
    fmt = multi_grounding_response_format(frame)
    assert fmt["type"] == "json_schema" and fmt["json_schema"]["strict"] is True
    schema = multi_grounding_json_schema(frame)
    item = schema["properties"]["objects"]["items"]
    for s in (schema, item):
        assert set(s["required"]) == set(s["properties"]) and s["additionalProperties"] is False
    assert item["properties"][box_key(frame)]["minItems"] == 4
    json.dumps(fmt)
    key = box_key(frame)
    vals = (
        [[0.1, 0.2, 0.5, 0.6], [0.6, 0.1, 0.9, 0.3]]
        if frame is BoxFrame.NORM1
        else [[100, 200, 500, 600], [600, 100, 900, 300]]
    )
    objects = [
        {key: v, "label": f"mug {i}", "category": "mug", "explanation": "coffee"} for i, v in enumerate(vals)
    ]
    kw = dict(frame=frame, orig_wh=(1000, 1000), input_wh=(1000, 1000))
    m = parse_multi_grounding(json.dumps({"objects": objects, "explanation": "two mugs"}), **kw)
    assert [b.label for b in m.boxes] == ["mug 0", "mug 1"] and m.explanation == "two mugs"
    m = parse_multi_grounding(json.dumps({"objects": [], "explanation": "nothing fits"}), **kw)
    assert m.absent and m.error is None and m.explanation == "nothing fits"


def test_multi_user_prompt_carries_query():
    assert "all the mugs" in multi_grounding_user_prompt("  all the mugs ")
