"""OpenAIGrounder's multi-target requests against the local fake chat-completions server."""

from __future__ import annotations

import asyncio
import json

import pytest
import test_openai as chat
from test_openai import FAST, echo_values, error, image, reply

from realm.models._openai import OpenAIGrounder
from realm.models._types import MultiGrounder, MultiGrounding, ground_multi_many

server = chat.server  # the fake chat-completions server fixture
no_api_key = chat.no_api_key  # autouse: no API key in the environment


def two_boxes(frame: str):
    fracs = [(0.1, 0.1, 0.3, 0.4), (0.5, 0.5, 0.9, 0.8)]
    key = "box_2d" if frame == "gemini" else "bbox_2d"

    def run(h, req):
        objects = [
            {key: echo_values(frame, f, req.image_size), "label": f"mug {i}"} for i, f in enumerate(fracs)
        ]
        reply(json.dumps({"objects": objects, "explanation": "two mugs"}))(h, req)

    return run


@pytest.mark.parametrize(
    ("model", "frame"), [("Qwen/Qwen2.5-VL-7B-Instruct", "qwen2.5"), ("gemini-2.5-flash", "gemini")]
)
def test_ground_multi_sends_the_multi_prompt_and_reads_every_box(server, model, frame):
    server.models = [model]
    server.default = two_boxes(frame)
    g = OpenAIGrounder(server.url, model, **FAST)
    assert isinstance(g, MultiGrounder)
    m = g.ground_multi(image(333, 250), "all the mugs")
    assert isinstance(m, MultiGrounding) and m.error is None and m.explanation == "two mugs"
    assert [b.label for b in m.boxes] == ["mug 0", "mug 1"]
    x0, y0, x1, y1 = m.boxes[1].box_xyxy
    assert abs(x0 - 0.5 * 333) < 1.5 and abs(y1 - 0.8 * 250) < 1.5
    body = server.posts()[-1].json
    assert "EVERY object" in body["messages"][0]["content"]
    assert body["response_format"]["json_schema"]["name"] == "realm_multi_grounding"
    assert "all the mugs" in body["messages"][1]["content"][0]["text"]  # the text precedes the image
    assert m.extra["attempts"] == 1 and m.extra["input_wh"] == list(server.posts()[-1].image_size)
    # the single-object path still sends the single-object prompt
    server.default = reply(json.dumps({"found": False, "bbox_2d": None, "explanation": "none"}))
    one = g.ground(image(333, 250), "the red mug")
    assert not one.found and "EVERY" not in server.posts()[-1].json["messages"][0]["content"]
    assert server.posts()[-1].json["response_format"]["json_schema"]["name"] == "realm_grounding"


def test_multi_absent_failure_async_and_many(server):
    server.default = reply(json.dumps({"objects": [], "explanation": "no knife here"}))
    g = OpenAIGrounder(server.url, "m", **FAST)
    m = asyncio.run(g.aground_multi(image(), "the knife"))
    assert m.absent and m.explanation == "no knife here" and m.error is None
    many = ground_multi_many(g, [image(seed=i) for i in range(3)], "the knife", concurrency=2)
    assert [x.absent for x in many] == [True, True, True]
    server.script.extend([error(500, "boom")] * 5)
    failed = OpenAIGrounder(server.url, "m", **(FAST | {"max_retries": 1})).ground_multi(image(), "the knife")
    assert failed.error is not None and "HTTP 500" in failed.error and not failed.absent and not failed.boxes
