"""Grounding prompt and JSON schema for multimodal LLMs (one JSON object per view).

The model is asked for exactly one JSON object::

    {"found": true, "bbox_2d": [x1, y1, x2, y2], "label": "...", "category": "...", "explanation": "..."}

with the coordinate frame of the chosen :class:`~realm.models._frames.BoxFrame` spelled out, and for
``{"found": false, "bbox_2d": null, ...}`` when no visible object fits. For the ``gemini`` frame the key
is ``box_2d`` in ``[ymin, xmin, ymax, xmax]`` order, the convention Gemini is trained on.
"""

from __future__ import annotations

from typing import Any

from realm.models._frames import WH, BoxFrame, parse_frame

SCHEMA_NAME = "realm_grounding"
"""``json_schema.name`` sent in ``response_format``."""


def box_key(frame: BoxFrame | str) -> str:
    """The JSON key the box is requested under for ``frame``."""
    return "box_2d" if parse_frame(frame) is BoxFrame.GEMINI else "bbox_2d"


def _frame_sentence(frame: BoxFrame, input_wh: WH) -> str:
    w, h = int(input_wh[0]), int(input_wh[1])
    if frame in (BoxFrame.QWEN25, BoxFrame.PIXELS):
        return (
            f"The image is {w} pixels wide and {h} pixels high. Give bbox_2d as [x1, y1, x2, y2] in absolute "
            f"pixel coordinates of this image: (x1, y1) is the top-left corner and (x2, y2) the bottom-right "
            f"corner of the box, x from 0 (left edge) to {w} (right edge), y from 0 (top edge) to {h} "
            f"(bottom edge). Use integers."
        )
    if frame is BoxFrame.NORM1000:
        return (
            "Give bbox_2d as [x1, y1, x2, y2] in coordinates normalised to 0-1000: x is 0 at the left edge and "
            "1000 at the right edge, y is 0 at the top edge and 1000 at the bottom edge, whatever the image "
            "size; (x1, y1) is the top-left and (x2, y2) the bottom-right corner of the box. Use integers."
        )
    if frame is BoxFrame.GEMINI:
        return (
            "Give box_2d as [ymin, xmin, ymax, xmax] normalised to 0-1000: y is 0 at the top edge and 1000 at "
            "the bottom edge, x is 0 at the left edge and 1000 at the right edge. Use integers."
        )
    return (
        "Give bbox_2d as [x1, y1, x2, y2] in fractions of the image size from 0.0 to 1.0: x is 0.0 at the left "
        "edge and 1.0 at the right edge, y is 0.0 at the top edge and 1.0 at the bottom edge; (x1, y1) is the "
        "top-left and (x2, y2) the bottom-right corner of the box. Use three decimals."
    )


def _example_box(frame: BoxFrame) -> str:
    return "[ymin, xmin, ymax, xmax]" if frame is BoxFrame.GEMINI else "[x1, y1, x2, y2]"


_IMPLICIT = (
    'The query may name the object directly ("the red mug") or only imply it through a need, a '
    'purpose or a situation ("what would I use if the sun is glaring?" means something like '
    "sunglasses, a cap or a sun hat). For an implicit query, first reason about which kind of object "
    "would answer it, then pick the visible object{s} in this image that best fit{fits}. Box only objects "
    "you can actually see; never box something that is merely plausible but not in the image."
)


def grounding_system_prompt(frame: BoxFrame | str, input_wh: WH) -> str:
    """System prompt asking for one JSON object with the box in ``frame``.

    ``input_wh``: (width, height) of the image as sent (stated in the pixel frames).
    """
    frame = parse_frame(frame)
    key = box_key(frame)
    example_box = _example_box(frame)
    return "\n".join(
        [
            "You are a precise visual grounding assistant. You are shown one image and a query about an "
            "object in it. Find the single object in the image that the query means and box it.",
            _IMPLICIT.format(s="", fits="s"),
            "If several objects fit, choose the most salient one. Box the whole visible extent of the object, "
            "tightly.",
            _frame_sentence(frame, input_wh),
            "Answer with exactly one JSON object and nothing else (no code fences, no prose):",
            f'{{"found": true, "{key}": {example_box}, "label": "<short name of the object, e.g. red mug>", '
            f'"category": "<one category word, e.g. mug>", "explanation": "<one short sentence: why this '
            f'object answers the query>"}}',
            "If no visible object fits the query, answer exactly:",
            f'{{"found": false, "{key}": null, "label": "", "category": "", "explanation": "<one short '
            f'sentence: why nothing fits>"}}',
        ]
    )


def grounding_user_prompt(query: str) -> str:
    """The user turn's text (it follows the image)."""
    return f"Query: {query.strip()}\nReply with the JSON object only."


def grounding_json_schema(frame: BoxFrame | str) -> dict[str, Any]:
    """JSON schema of the answer object (strict-mode compatible: every key required, no extras)."""
    key = box_key(frame)
    return {
        "type": "object",
        "properties": {
            "found": {"type": "boolean"},
            key: {
                "anyOf": [
                    {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
                    {"type": "null"},
                ]
            },
            "label": {"type": "string"},
            "category": {"type": "string"},
            "explanation": {"type": "string"},
        },
        "required": ["found", key, "label", "category", "explanation"],
        "additionalProperties": False,
    }


def grounding_response_format(frame: BoxFrame | str) -> dict[str, Any]:
    """The OpenAI chat-completions ``response_format`` value requesting :func:`grounding_json_schema`."""
    return {
        "type": "json_schema",
        "json_schema": {"name": SCHEMA_NAME, "strict": True, "schema": grounding_json_schema(frame)},
    }


# ------------------------------------------------------------------------------------ several targets

MULTI_SCHEMA_NAME = "realm_multi_grounding"
"""``json_schema.name`` of the multi-target answer."""


def multi_grounding_system_prompt(frame: BoxFrame | str, input_wh: WH) -> str:
    """System prompt asking for EVERY object the query means (zero, one or several), one JSON object.

    The answer is ``{"objects": [{"<box key>": [...], "label", "category", "explanation"}, ...],
    "explanation": "..."}`` with ``"objects": []`` when nothing visible fits (read by
    :func:`realm.models._parse.parse_multi_grounding`). ``input_wh`` as in :func:`grounding_system_prompt`.
    """
    frame = parse_frame(frame)
    key = box_key(frame)
    item = (
        f'{{"{key}": {_example_box(frame)}, "label": "<short name of the object, e.g. red mug>", '
        f'"category": "<one category word, e.g. mug>", "explanation": "<one short sentence: why this '
        f'object answers the query>"}}'
    )
    return "\n".join(
        [
            "You are a precise visual grounding assistant. You are shown one image and a query about "
            "objects in it. Find EVERY object in the image that the query means and box each one; the "
            'query may mean one object ("the red mug"), several ("all the mugs", "the bowl and the '
            'spoon"), or something that is not in this image at all.',
            _IMPLICIT.format(s="s", fits=""),
            "Box each matching object once, tightly, over its whole visible extent. Do not add objects the "
            "query does not mean, and do not box the same object twice.",
            _frame_sentence(frame, input_wh),
            "Answer with exactly one JSON object and nothing else (no code fences, no prose), one entry "
            "per matching object:",
            f'{{"objects": [{item}, ...], "explanation": "<one short sentence about the answer as a whole>"}}',
            "If no visible object fits the query, answer exactly:",
            '{"objects": [], "explanation": "<one short sentence: why nothing fits>"}',
        ]
    )


def multi_grounding_user_prompt(query: str) -> str:
    """The user turn's text of the multi-target prompt (it follows the image)."""
    return f"Query: {query.strip()}\nReply with the JSON object only; list every matching object, or none."


def multi_grounding_json_schema(frame: BoxFrame | str) -> dict[str, Any]:
    """JSON schema of the multi-target answer (strict-mode compatible)."""
    single = grounding_json_schema(frame)
    key = box_key(frame)
    box = single["properties"][key]["anyOf"][0]
    item_keys = [key, "label", "category", "explanation"]
    item = {
        "type": "object",
        "properties": {k: (box if k == key else {"type": "string"}) for k in item_keys},
        "required": item_keys,
        "additionalProperties": False,
    }
    return {
        "type": "object",
        "properties": {"objects": {"type": "array", "items": item}, "explanation": {"type": "string"}},
        "required": ["objects", "explanation"],
        "additionalProperties": False,
    }


def multi_grounding_response_format(frame: BoxFrame | str) -> dict[str, Any]:
    """The ``response_format`` value requesting :func:`multi_grounding_json_schema`."""
    return {
        "type": "json_schema",
        "json_schema": {
            "name": MULTI_SCHEMA_NAME,
            "strict": True,
            "schema": multi_grounding_json_schema(frame),
        },
    }
