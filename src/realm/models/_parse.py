"""Tolerant parser of grounding replies: whatever a multimodal LLM writes -> one :class:`Grounding`.

:func:`parse_grounding` never raises on any reply text. It reads, in this order:

1. Box tokens: ``<|box_start|>(x1,y1),(x2,y2)<|box_end|>`` (Qwen-VL), ``<box>[[x1,y1,x2,y2]]</box>``
   (InternVL) with their ``<|object_ref_start|>``/``<ref>`` labels.
2. JSON (also inside code fences or prose, double-encoded, or relaxed: single quotes, Python literals
   ``True``/``None``, tuples, unquoted keys, trailing commas, comments, ``NaN``), and truncated JSON
   (closed at the last complete element; a number cut off at the very end is never trusted). Objects
   may use key aliases (``bbox_2d``, ``box_2d``, ``bbox``, ``box``, ``bbox2d``, ``bounding_box``,
   ``coordinates``, ...), nest their objects (``{"objects": [...]}``) or come as a list of objects
   (Qwen's ``[{"bbox_2d": ..., "label": ...}, ...]``): the most confident (else the first) valid box
   wins and the rest are kept in ``extra["others"]``. Box values may be strings, point pairs
   ``[[x1, y1], [x2, y2]]`` or dicts ``{"x1": .., "y1": .., ...}``.
3. ``"bbox": [..]``-like fragments, point pairs ``(x1,y1),(x2,y2)`` and bare ``[n, n, n, n]`` lists.
4. Otherwise: a not-found sentence ("there is no ...") is a clean not-found, a refusal ("I'm sorry,
   I can't ...") or anything else is ``found=False`` with an ``error``.

The four model values are read in the model's :class:`BoxFrame`, converted to original pixels,
inverted corners are swapped, the box is clipped to the image, and rejected when non-finite or when
less than ``min_side_px`` is left on a side.
"""

from __future__ import annotations

import ast
import json
import math
import re
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from realm.models._frames import WH, BoxFrame, frame_extent, from_model_frame, parse_frame
from realm.models._types import GroundedBox, Grounding, MultiGrounding, box_iou_xyxy

MAX_REPLY_CHARS = 20_000
"""Only this many characters of a reply (after any ``<think>`` block) are read."""
MAX_LITERAL_CHARS = 10_000
"""Python-literal reading (``ast.literal_eval``) is tried only on spans up to this length."""
MAX_CANDIDATES = 32
"""At most this many JSON-looking spans are tried per text."""
MAX_DEPTH = 32
"""JSON-looking spans nested deeper than this are not read (no grounding answer nests so deep)."""
REPAIR_COMMAS = 8
"""A truncated span is closed at most at this many of its last commas before giving up."""
MAX_OBJECTS = 64
"""At most this many objects of a list answer are considered."""
MAX_FIELD_CHARS = 500
"""label / category / explanation are cut to this length."""
OUT_OF_FRAME_TOLERANCE = 0.02
"""Values beyond the frame's range by more than this fraction are flagged in ``extra["out_of_frame"]``."""
DUPLICATE_BOX_IOU = 0.95
"""A multi-target answer's box overlapping an earlier kept one by at least this IoU is a repeat: dropped."""

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_QNUM = rf"[\"']?\s*({_NUM})\s*[\"']?"
_NUM_RE = re.compile(_NUM)
_NUM_FULL_RE = re.compile(rf"\s*({_NUM})\s*(?:px|pixels?)?\s*", re.I)
_NONFINITE_RE = re.compile(r"\s*[-+]?(?:nan|inf|infinity)\s*", re.I)
_NONFINITE_WORD_RE = re.compile(r"(?<![a-z])(?:nan|inf(?:inity)?)(?![a-z])", re.I)
_CUT_NUMBER_RE = re.compile(r"(?<![\w.])[-+]?(?:\d[\d.]*|\.\d+)(?:[eE][-+]?\d*)?$")
_FENCE_RE = re.compile(r"```[\w+-]*[ \t]*\n?(.*?)(?:```|\Z)", re.S)
_TOKEN_BOX_RE = re.compile(r"(?:<\|box_start\|>|<box>)(.{0,200}?)(?:<\|box_end\|>|</box>)", re.S)
_TOKEN_REF_RE = re.compile(
    r"(?:<\|object_ref_start\|>|<ref>)(.{0,200}?)(?:<\|object_ref_end\|>|</ref>)", re.S
)
_KEY_BOX_RE = re.compile(
    r"(?:bbox_?2d|box_?2d|bounding[ _]?box|bbox|box|coordinates|coords)[\"']?\s*[:=]\s*[\[(]\s*"
    rf"{_QNUM}\s*,\s*{_QNUM}\s*,\s*{_QNUM}\s*,\s*{_QNUM}\s*[\])]",
    re.I,
)
_POINT_PAIR_RE = re.compile(
    rf"[\[(]\s*({_NUM})\s*,\s*({_NUM})\s*[\])]\s*,?\s*(?:to|-|and)?\s*[\[(]\s*({_NUM})\s*,\s*({_NUM})\s*[\])]",
    re.I,
)
_BARE_BOX_RE = re.compile(rf"[\[(]\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*[\])]")
_NOT_FOUND_RE = re.compile(
    r"\b(?:not (?:found|visible|present|shown|in (?:the|this) (?:image|picture|photo|scene))"
    r"|no (?:such|matching|visible|relevant) (?:object|item|thing)s?"
    r"|(?:there|i) (?:is|are|see) (?:no|not any|nothing)\b"
    r"|does(?: not|n't) (?:appear|seem to be|exist|contain|show)"
    r"|(?:can ?not|can't|could ?not|couldn't|unable to) (?:find|see|locate|spot|identify any)"
    r"|nothing (?:in|matches|fits))",
    re.I,
)
_REFUSAL_RE = re.compile(
    r"\b(?:i'?m sorry|i am sorry|i apologi[sz]e|i can(?:'|no)?t (?:help|assist|do|comply|provide|process)"
    r"|i cannot|i'?m (?:not able|unable)|i am (?:not able|unable)|as an ai\b)",
    re.I,
)

_BOX_KEYS = frozenset(
    {"bbox_2d", "box_2d", "bbox2d", "box2d", "bbox", "box", "bounding_box", "boundingbox", "bbox_xyxy"}
    | {"box_xyxy", "xyxy", "coordinates", "coords", "bounding_box_2d", "rect", "bndbox"}
)
_LABEL_KEYS = ("label", "name", "object", "object_name", "target", "ref", "phrase")
_CATEGORY_KEYS = ("category", "class", "class_name", "category_name", "type")
_EXPLANATION_KEYS = ("explanation", "reason", "reasoning", "rationale", "why", "description", "thought")
_FOUND_KEYS = ("found", "exists", "present", "visible", "is_found", "is_present", "detected")
_SCORE_KEYS = ("score", "confidence", "conf", "probability", "prob")
_CONTAINER_KEYS = frozenset(
    {"objects", "results", "detections", "boxes", "bboxes", "predictions", "items", "answer", "result"}
    | {"output", "response", "data", "object_list", "targets", "grounding", "prediction"}
)
_CORNER_NAMES = (
    ("x1", "y1", "x2", "y2"),
    ("xmin", "ymin", "xmax", "ymax"),
    ("x_min", "y_min", "x_max", "y_max"),
    ("left", "top", "right", "bottom"),
    ("x0", "y0", "x1", "y1"),
)
_PAIRS = {"{": "}", "[": "]", "(": ")"}


def parse_grounding(
    text: Any, *, frame: BoxFrame | str, orig_wh: WH, input_wh: WH, min_side_px: float = 1.0
) -> Grounding:
    """Parse one model reply into a :class:`Grounding` (box in XYXY original pixels). Never raises on ``text``.

    ``frame``: the frame the model was asked to answer in; ``orig_wh``: (width, height) of the original
    image; ``input_wh``: (width, height) of the image as sent; ``min_side_px``: boxes with a side
    shorter than this (original pixels, after clipping) are rejected. ``raw_text`` keeps ``text``.
    """
    frame = parse_frame(frame)
    assert orig_wh[0] > 0 and orig_wh[1] > 0 and input_wh[0] > 0 and input_wh[1] > 0, (orig_wh, input_wh)
    raw = text if isinstance(text, str) else ("" if text is None else _safe_str(text))
    try:
        return _parse(
            raw, frame, (int(orig_wh[0]), int(orig_wh[1])), (int(input_wh[0]), int(input_wh[1])), min_side_px
        )
    except Exception as exc:  # the contract is "never raises": report instead
        return Grounding(
            found=False,
            box_xyxy=None,
            raw_text=raw,
            error=_one_line(f"parser failure: {type(exc).__name__}: {exc}"),
        )


def parse_multi_grounding(
    text: Any, *, frame: BoxFrame | str, orig_wh: WH, input_wh: WH, min_side_px: float = 1.0
) -> MultiGrounding:
    """Parse a reply to the multi-target prompt into a :class:`MultiGrounding`. Never raises on ``text``.

    Reads everything :func:`parse_grounding` reads, and keeps EVERY valid box instead of the best one:
    all objects of a list / ``{"objects": [...]}`` answer (or of several JSON objects in prose), every
    box token, several boxes under one key or in one InternVL ``<box>`` tag. ``{"objects": []}``, ``[]``,
    a ``"found": false`` object (the single-object shape) or a not-found sentence are a clean absent
    answer. Boxes are ordered most confident first when the model scored them (so the first box is
    the one :func:`parse_grounding` picks), else in the model's order; repeats (IoU >=
    :data:`DUPLICATE_BOX_IOU` with an earlier box) are dropped; invalid boxes beside valid ones are
    reported in ``extra["rejected"]``. Arguments as for :func:`parse_grounding`.
    """
    frame = parse_frame(frame)
    assert orig_wh[0] > 0 and orig_wh[1] > 0 and input_wh[0] > 0 and input_wh[1] > 0, (orig_wh, input_wh)
    raw = text if isinstance(text, str) else ("" if text is None else _safe_str(text))
    ctx = _Ctx(
        frame, (int(orig_wh[0]), int(orig_wh[1])), (int(input_wh[0]), int(input_wh[1])), min_side_px, raw
    )
    try:
        return _decide_multi(_read(ctx, multi=True), ctx)
    except Exception as exc:  # the contract is "never raises": report instead
        return MultiGrounding(
            (), raw_text=raw, error=_one_line(f"parser failure: {type(exc).__name__}: {exc}")
        )


# ----------------------------------------------------------------------------------------------- top level


@dataclass
class _Pick:
    """What one JSON object (or bare list) says."""

    values: list[float] | None = None
    box_error: str | None = None
    has_box: bool = False
    found: bool | None = None
    label: str = ""
    category: str = ""
    explanation: str = ""
    score: float | None = None
    extra_values: list[list[float]] = field(default_factory=list)
    """Further boxes given under the same key (multi-target answers only; single ones use ``values``)."""


@dataclass
class _Ctx:
    frame: BoxFrame
    orig_wh: WH
    input_wh: WH
    min_side_px: float
    raw: str


@dataclass
class _Reading:
    """What a reply holds, before the single- or multi-target decision."""

    picks: list[_Pick] = field(default_factory=list)
    how: str = ""
    empty: bool = False
    """An explicit empty list of objects (``[]``, ``{"objects": []}``): a clean "none"."""
    explanation: str = ""
    """The answer's top-level explanation (multi-target answers)."""
    none_text: str | None = None
    """A prose not-found sentence."""
    error: str | None = None


def _parse(raw: str, frame: BoxFrame, orig_wh: WH, input_wh: WH, min_side_px: float) -> Grounding:
    ctx = _Ctx(frame, orig_wh, input_wh, min_side_px, raw)
    r = _read(ctx, multi=False)
    if r.error is not None:
        return _fail(ctx, r.error)
    if r.none_text is not None:
        return Grounding(
            found=False, box_xyxy=None, explanation=r.none_text, raw_text=raw, extra=_base_extra(ctx)
        )
    return _decide(r.picks, ctx, r.how)


def _read(ctx: _Ctx, *, multi: bool) -> _Reading:
    text = _strip_think(ctx.raw).strip()[:MAX_REPLY_CHARS]
    if not text:
        return _Reading(error="empty reply")
    got = _from_tokens(text, ctx)
    if got is None:
        got = _from_structured_multi(text, ctx) if multi else _from_structured(text, ctx)
    if got is not None:
        return got
    for regex, how in ((_KEY_BOX_RE, "key-regex"), (_POINT_PAIR_RE, "point-pair"), (_BARE_BOX_RE, "numbers")):
        found = list(regex.finditer(text))[:MAX_OBJECTS] if multi and regex is _KEY_BOX_RE else []
        m = regex.search(text)
        if m is not None:
            ms = found or [m]
            return _Reading([_Pick(values=[float(g) for g in x.groups()], has_box=True) for x in ms], how)

    if _NOT_FOUND_RE.search(text):
        return _Reading(none_text=_field(text))
    if _REFUSAL_RE.search(text):
        return _Reading(error=f"model refused: {_one_line(text)[:120]}")
    return _Reading(error="no box found in reply")


def _strip_think(text: str) -> str:
    """Drop a reasoning ``<think>...</think>`` block (keep what follows; keep an unclosed one's content)."""
    if "</think>" in text:
        return text.rsplit("</think>", 1)[1]
    return text.replace("<think>", "", 1) if text.lstrip().startswith("<think>") else text


def _sources(text: str) -> list[str]:
    """The texts JSON is looked for in, in order: code fences, the unescaped text, the text."""
    sources = [m.group(1) for m in _FENCE_RE.finditer(text)][:4] + [text]
    if '\\"' in text:  # JSON printed with escaped quotes: read the unescaped text first
        sources.insert(0, text.replace('\\"', '"'))
    return sources


def _decoded(src: str) -> Iterator[tuple[Any, str]]:
    """:func:`_objects_in` with double-encoded JSON strings decoded."""
    for obj, how in _objects_in(src):
        if isinstance(obj, str):  # double-encoded JSON
            inner = next(iter(_objects_in(obj.strip())), None)
            if inner is None:
                continue
            obj, how = inner[0], f"{inner[1]}+double-encoded"
        yield obj, how


def _decisive(picks: list[_Pick]) -> bool:
    return any(p.has_box or p.found is not None for p in picks)


def _from_structured(text: str, ctx: _Ctx) -> _Reading | None:
    """First decisive answer from the JSON-like parts of ``text`` (fences first), else None."""
    for src in _sources(text):
        for obj, how in _decoded(src):
            picks = _picks(obj, ctx.frame, 0)
            if _decisive(picks):
                return _Reading(picks, how)
    return None


def _from_structured_multi(text: str, ctx: _Ctx) -> _Reading | None:
    """Every decisive object of the first source that has one (or an explicit empty list), else None."""
    for src in _sources(text):
        got = _Reading()
        for obj, how in _decoded(src):
            picks = _picks(obj, ctx.frame, 0)
            if _decisive(picks):
                got.picks.extend(picks)
            elif not _empty_container(obj, 0):
                continue
            else:
                got.empty = True
            got.how = got.how or how
            got.explanation = got.explanation or _top_explanation(obj)
            if len(got.picks) >= MAX_OBJECTS:
                break
        if got.picks or got.empty:
            got.empty = not got.picks
            return got
    return None


def _empty_container(obj: Any, depth: int) -> bool:
    """``[]`` or an object whose objects list (``objects``, ``results``, ...) is empty."""
    if isinstance(obj, list | tuple):
        return len(obj) == 0
    if isinstance(obj, dict) and depth <= 4:
        return any(
            _norm_key(k) in _CONTAINER_KEYS and isinstance(v, list | dict) and _empty_container(v, depth + 1)
            for k, v in obj.items()
        )
    return False


def _top_explanation(obj: Any) -> str:
    if not isinstance(obj, dict):
        return ""
    return _field(_first({_norm_key(k): v for k, v in obj.items()}, _EXPLANATION_KEYS))


def _from_tokens(text: str, ctx: _Ctx) -> _Reading | None:
    boxes = list(_TOKEN_BOX_RE.finditer(text))[:MAX_OBJECTS]
    if not boxes:
        return None
    refs = [m.group(1).strip() for m in _TOKEN_REF_RE.finditer(text)]
    picks = []
    for i, m in enumerate(boxes):
        nums = _NUM_RE.findall(m.group(1))
        p = _Pick(has_box=True, label=_field(refs[i] if i < len(refs) else (refs[0] if refs else "")))
        if len(nums) >= 4:
            p.values = [float(v) for v in nums[:4]]
            if len(nums) % 4 == 0:  # InternVL writes several boxes in one tag: [[..], [..]]
                p.extra_values = [[float(v) for v in nums[i : i + 4]] for i in range(4, len(nums), 4)]
        else:
            p.box_error = f"box token holds {len(nums)} numbers, expected 4"
        picks.append(p)
    return _Reading(picks, "box-tokens")


# ----------------------------------------------------------------------------------------- interpretation


def _picks(obj: Any, frame: BoxFrame, depth: int) -> list[_Pick]:
    if depth > 4:
        return []
    if isinstance(obj, dict):
        pick = _pick_from_dict(obj, frame)
        if pick is not None:
            return [pick]
        for k, v in obj.items():
            if _norm_key(k) in _CONTAINER_KEYS and isinstance(v, list | dict):
                inner = _picks(v, frame, depth + 1)
                if inner:
                    return inner
        return []
    if isinstance(obj, list | tuple):
        if _looks_like_box(obj):
            values, err = _box_values(obj, frame)
            return [_Pick(values=values, box_error=err, has_box=True)]
        out: list[_Pick] = []
        for el in list(obj)[:MAX_OBJECTS]:
            out.extend(_picks(el, frame, depth + 1))
        return out
    return []


def _pick_from_dict(d: dict, frame: BoxFrame) -> _Pick | None:
    keys = {_norm_key(k): v for k, v in d.items()}
    p = _Pick(
        found=_bool_like(_first(keys, _FOUND_KEYS)),
        label=_field(_first(keys, _LABEL_KEYS)),
        category=_field(_first(keys, _CATEGORY_KEYS)),
        explanation=_field(_first(keys, _EXPLANATION_KEYS)),
        score=_float_or_none(_first(keys, _SCORE_KEYS)),
    )
    box_key = next((k for k in keys if k in _BOX_KEYS), None)
    if box_key is not None:
        value = keys[box_key]
        p.has_box = True
        if value is None or (isinstance(value, list | str) and len(value) == 0):
            if p.found is None:
                p.found = False
            elif p.found:
                p.box_error = "the reply says found but gives no box"
        else:
            p.values, p.box_error = _box_values(value, frame)
            if (
                isinstance(value, list | tuple)
                and len(value) >= 2
                and all(isinstance(v, list | tuple) and _looks_like_box(v) for v in value)
            ):
                rest = [_box_values(v, frame)[0] for v in list(value)[1:MAX_OBJECTS]]
                p.extra_values = [v for v in rest if v is not None]
        return p
    values, err = _corner_dict(d, frame)
    if values is not None or err is not None:
        p.values, p.box_error, p.has_box = values, err, True
        return p
    return p if p.found is not None else None


def _looks_like_box(seq: list | tuple) -> bool:
    """[n, n, n, n], [[x1, y1], [x2, y2]] or [[n, n, n, n]]."""
    if len(seq) == 4 and all(_numberish(v) for v in seq):
        return True
    if len(seq) == 2 and all(
        isinstance(v, list | tuple) and len(v) == 2 and all(_numberish(u) for u in v) for v in seq
    ):
        return True
    return (
        len(seq) == 1
        and isinstance(seq[0], list | tuple)
        and len(seq[0]) == 4
        and all(_numberish(v) for v in seq[0])
    )


def _box_values(value: Any, frame: BoxFrame) -> tuple[list[float] | None, str | None]:
    """(four model values, None) or (None, why the value is no box)."""
    if isinstance(value, dict):
        values, err = _corner_dict(value, frame)
        return (
            (values, err)
            if values is not None or err is not None
            else (None, "box object has no corner keys")
        )
    if isinstance(value, str):
        if _NONFINITE_WORD_RE.search(value):
            return None, "non-finite coordinate in box"
        nums = _NUM_RE.findall(value)
        if len(nums) != 4:
            return None, f"box string holds {len(nums)} numbers, expected 4"
        return [float(v) for v in nums], None
    if isinstance(value, list | tuple):
        flat: list[Any] = list(value)
        if len(flat) == 1 and isinstance(flat[0], list | tuple):
            flat = list(flat[0])
        elif len(flat) == 2 and all(isinstance(v, list | tuple) and len(v) == 2 for v in flat):
            flat = [*flat[0], *flat[1]]
        elif flat and all(isinstance(v, list | tuple) for v in flat):
            flat = list(flat[0])  # several boxes under one key: the first
        if len(flat) != 4:
            return None, f"box has {len(flat)} values, expected 4"
        out = [_to_float(v) for v in flat]
        if any(v is None for v in out):
            return None, "box values are not numbers"
        return [float(v) for v in out if v is not None], None
    return None, f"box is a {type(value).__name__}, expected 4 numbers"


def _corner_dict(d: dict, frame: BoxFrame) -> tuple[list[float] | None, str | None]:
    """Named corners / xywh -> four values in the model's order; (None, None) when ``d`` names none."""
    keys = {_norm_key(k): v for k, v in d.items()}
    xyxy: list[Any] | None = None
    for names in _CORNER_NAMES:
        if all(n in keys for n in names):
            xyxy = [keys[n] for n in names]
            break
    if xyxy is None and all(n in keys for n in ("x", "y")) and any(n in keys for n in ("w", "width")):
        x, y = _to_float(keys["x"]), _to_float(keys["y"])
        w, h = _to_float(keys.get("w", keys.get("width"))), _to_float(keys.get("h", keys.get("height")))
        if None in (x, y, w, h):
            return None, "box values are not numbers"
        xyxy = [x, y, x + w, y + h]  # type: ignore[operator]
    if xyxy is None:
        return None, None
    vals = [_to_float(v) for v in xyxy]
    if any(v is None for v in vals):
        return None, "box values are not numbers"
    x0, y0, x1, y1 = (float(v) for v in vals if v is not None)
    return ([y0, x0, y1, x1] if frame is BoxFrame.GEMINI else [x0, y0, x1, y1]), None


# -------------------------------------------------------------------------------------------- decisions


def _decide(picks: list[_Pick], ctx: _Ctx, how: str) -> Grounding:
    """Choose among the objects of one answer and validate the chosen box."""
    valid: list[tuple[_Pick, tuple[float, float, float, float], dict]] = []
    first_error: tuple[_Pick, str] | None = None
    ignored: list[list[float]] = []
    for p in picks:
        if p.values is None:
            if p.box_error and first_error is None:
                first_error = (p, p.box_error)
            continue
        if p.found is False:
            ignored.append(p.values)
            continue
        box, err, flags = _validate(p.values, ctx)
        if box is None:
            if first_error is None:
                first_error = (p, err or "invalid box")
            continue
        valid.append((p, box, flags))
    extra = _base_extra(ctx)
    extra["format"] = how
    if valid:
        scored = [v for v in valid if v[0].score is not None]
        best = max(scored, key=lambda v: v[0].score) if scored else valid[0]  # type: ignore[arg-type, return-value]
        p, box, flags = best
        extra.update(flags)
        extra["model_values"] = list(p.values or [])
        if p.score is not None:
            extra["score"] = p.score
        others = [
            {"box_xyxy": list(b), "label": q.label, **({"score": q.score} if q.score is not None else {})}
            for q, b, _ in valid
            if q is not p
        ]
        if others:
            extra["others"] = others
        return _answer(p, ctx, extra, box=box)
    not_found = next((p for p in picks if p.found is False), None)
    if not_found is not None and first_error is None:
        if ignored:
            extra["ignored_box"] = ignored[0]
        return _answer(not_found, ctx, extra)
    p, err = (
        first_error if first_error is not None else (picks[0] if picks else _Pick(), "no box found in reply")
    )
    return _answer(p, ctx, extra, error=err)


def _answer(
    p: _Pick,
    ctx: _Ctx,
    extra: dict,
    *,
    box: tuple[float, float, float, float] | None = None,
    error: str | None = None,
) -> Grounding:
    """The answer that ``p`` names: found with ``box``, else not found (``error`` set when unusable)."""
    return Grounding(
        found=box is not None,
        box_xyxy=box,
        label=p.label,
        category=p.category,
        explanation=p.explanation,
        raw_text=ctx.raw,
        error=error,
        extra=extra,
    )


def _decide_multi(r: _Reading, ctx: _Ctx) -> MultiGrounding:
    """Keep every valid box of one answer (see :func:`parse_multi_grounding`)."""
    extra = _base_extra(ctx)
    if r.error is not None:
        return MultiGrounding((), raw_text=ctx.raw, error=r.error, extra=extra)
    if r.none_text is not None:
        return MultiGrounding((), absent=True, explanation=r.none_text, raw_text=ctx.raw, extra=extra)
    extra["format"] = r.how
    if r.empty:
        if "truncated" in r.how:  # '{"objects": [' cut off: not a confident "none"
            return MultiGrounding(
                (), raw_text=ctx.raw, error="reply truncated before any object", extra=extra
            )
        return MultiGrounding((), absent=True, explanation=r.explanation, raw_text=ctx.raw, extra=extra)
    boxes: list[GroundedBox] = []
    rejected: list[str] = []
    ignored: list[list[float]] = []
    for p in r.picks:
        if p.values is None:
            if p.box_error:
                rejected.append(p.box_error)
            continue
        if p.found is False:
            ignored.extend([p.values, *p.extra_values])
            continue
        for values in [p.values, *p.extra_values]:
            box, err, flags = _validate(values, ctx)
            if box is None:
                rejected.append(err or "invalid box")
                continue
            extra_box = {**flags, "model_values": list(values)}
            boxes.append(GroundedBox(box, p.label, p.category, p.explanation, p.score, extra_box))
    # most confident first (stable: ties and unscored boxes keep the model's order)
    boxes.sort(key=lambda b: (b.score is None, -(b.score or 0.0)))
    kept: list[GroundedBox] = []
    for b in boxes:
        if all(box_iou_xyxy(b.box_xyxy, k.box_xyxy) < DUPLICATE_BOX_IOU for k in kept):
            kept.append(b)
    if len(kept) < len(boxes):
        extra["duplicates"] = len(boxes) - len(kept)
    if rejected:
        extra["rejected"] = rejected
    if ignored:
        extra["ignored_box"] = ignored[0]
    if kept:
        return MultiGrounding(
            tuple(kept[:MAX_OBJECTS]), explanation=r.explanation, raw_text=ctx.raw, extra=extra
        )
    not_found = next((p for p in r.picks if p.found is False), None)
    if not_found is not None and not rejected:
        why = r.explanation or not_found.explanation
        return MultiGrounding((), absent=True, explanation=why, raw_text=ctx.raw, extra=extra)
    error = rejected[0] if rejected else "no box found in reply"
    return MultiGrounding((), explanation=r.explanation, raw_text=ctx.raw, error=error, extra=extra)


def _validate(
    values: list[float], ctx: _Ctx
) -> tuple[tuple[float, float, float, float] | None, str | None, dict]:
    """Model values -> clipped XYXY original pixels, or (None, why)."""
    if not all(math.isfinite(v) for v in values):
        return None, "non-finite coordinate in box", {}
    flags: dict[str, Any] = {}
    ext_x, ext_y = frame_extent(ctx.frame, ctx.input_wh)
    extents = (ext_y, ext_x, ext_y, ext_x) if ctx.frame is BoxFrame.GEMINI else (ext_x, ext_y, ext_x, ext_y)
    if any(
        v < -OUT_OF_FRAME_TOLERANCE * e or v > (1 + OUT_OF_FRAME_TOLERANCE) * e
        for v, e in zip(values, extents, strict=True)
    ):
        flags["out_of_frame"] = True
    x0, y0, x1, y1 = from_model_frame(values, ctx.frame, ctx.orig_wh, ctx.input_wh)
    if x0 > x1 or y0 > y1:
        flags["swapped"] = True
        x0, x1 = min(x0, x1), max(x0, x1)
        y0, y1 = min(y0, y1), max(y0, y1)
    if x1 - x0 <= 0 or y1 - y0 <= 0:
        return None, "zero-area box", flags
    w, h = ctx.orig_wh
    cx0, cy0, cx1, cy1 = (
        min(max(x0, 0.0), w),
        min(max(y0, 0.0), h),
        min(max(x1, 0.0), w),
        min(max(y1, 0.0), h),
    )
    if (cx0, cy0, cx1, cy1) != (x0, y0, x1, y1):
        flags["clipped"] = True
    if cx1 - cx0 <= 0 or cy1 - cy0 <= 0:
        return None, "box lies outside the image", flags
    if cx1 - cx0 < ctx.min_side_px or cy1 - cy0 < ctx.min_side_px:
        return None, f"box thinner than {ctx.min_side_px:g} px inside the image", flags
    return (cx0, cy0, cx1, cy1), None, flags


def _fail(ctx: _Ctx, error: str) -> Grounding:
    return Grounding(found=False, box_xyxy=None, raw_text=ctx.raw, error=error, extra=_base_extra(ctx))


def _base_extra(ctx: _Ctx) -> dict[str, Any]:
    return {"frame": ctx.frame.value}


# ----------------------------------------------------------------------------------- JSON-ish loading


def json_objects(text: str) -> list[dict[str, Any]]:
    """The JSON-like objects (dicts) in a model reply, in order, read as tolerantly as grounding replies
    are (code fences, relaxed JSON, Python literals, truncation)."""
    return [obj for obj, _ in _objects_in(_strip_think(text)) if isinstance(obj, dict)]


def _objects_in(text: str) -> Iterator[tuple[Any, str]]:
    """Parsed JSON-like values found in ``text``, in order, with how each was read."""
    whole = _loads(text)
    if whole is not None and isinstance(whole[0], dict | list | str):
        yield whole
        return
    i, tried = 0, 0
    n = len(text)
    while i < n and tried < MAX_CANDIDATES:
        j = _next_open(text, i)
        if j < 0:
            return
        tried += 1
        end, stack, in_string, commas = _scan(text, j)
        if end is not None:
            got = _loads(text[j:end])
            if got is not None:
                yield got
                i = end
                continue
        elif stack:  # ran off the end: truncated
            got = _repair(text[j:], stack, in_string, [(c - j, s) for c, s in commas])
            if got is not None:
                yield got[0], got[1] + "+truncated"
                return
        i = j + 1  # look inside


def _next_open(text: str, i: int) -> int:
    a, b = text.find("{", i), text.find("[", i)
    return min(a, b) if a >= 0 and b >= 0 else max(a, b)


def _scan(s: str, start: int) -> tuple[int | None, list[str], str | None, list[tuple[int, tuple[str, ...]]]]:
    """Bracket-match from ``s[start]``: (end or None, open stack at the end, open quote, commas+stacks)."""
    stack: list[str] = []
    quote: str | None = None
    escaped = False
    commas: deque[tuple[int, tuple[str, ...]]] = deque(maxlen=REPAIR_COMMAS)
    for i in range(start, len(s)):
        ch = s[i]
        if quote is not None:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote and (quote == '"' or _closes_single(s, i)):
                quote = None
            continue
        if ch == '"' or (ch == "'" and _opens_single(s, i)):
            quote = ch
        elif ch in "{[":
            stack.append(ch)
            if len(stack) > MAX_DEPTH:
                return None, [], None, []
        elif ch in "}]":
            if not stack or _PAIRS[stack[-1]] != ch:
                return None, [], None, []
            stack.pop()
            if not stack:
                return i + 1, [], None, []
        elif ch == ",":
            commas.append((i, tuple(stack)))
    return None, stack, quote, list(commas)


def _opens_single(s: str, i: int) -> bool:
    """A ``'`` opens a string (not an apostrophe) when it follows one of ``{[(,:`` or starts the text."""
    j = i - 1
    while j >= 0 and s[j] in " \t\r\n":
        j -= 1
    return j < 0 or s[j] in "{[(,:"


def _closes_single(s: str, i: int) -> bool:
    """A ``'`` inside a single-quoted string closes it when followed by ``,:}])`` or the end."""
    j = i + 1
    while j < len(s) and s[j] in " \t\r\n":
        j += 1
    return j >= len(s) or s[j] in ",:}])"


def _repair(
    s: str, stack: list[str], in_string: str | None, commas: list[tuple[int, tuple[str, ...]]]
) -> tuple[Any, str] | None:
    """Close a truncated value: at the cut (unless a number was cut), else at the last complete element."""
    body = s.rstrip()
    tail_cut_number = in_string is None and _CUT_NUMBER_RE.search(body) is not None
    if not tail_cut_number:
        fixed = body + (in_string or "")
        fixed = fixed.rstrip()
        if fixed.endswith(","):
            fixed = fixed[:-1]
        elif fixed.endswith(":"):
            fixed += " null"
        got = _loads(fixed + "".join(_PAIRS[c] for c in reversed(stack)))
        if got is not None:
            return got[0], "repaired"
    for pos, st in reversed(commas):
        got = _loads(s[:pos] + "".join(_PAIRS[c] for c in reversed(st)))
        if got is not None:
            return got[0], "repaired"
    return None


def _loads(text: str) -> tuple[Any, str] | None:
    """Strict JSON, then relaxed JSON, then a Python literal; None when none parses."""
    text = text.strip()
    if not text:
        return None
    try:
        return json.loads(text), "json"
    except (ValueError, RecursionError):
        pass
    try:
        return json.loads(_relax(text)), "relaxed-json"
    except (ValueError, RecursionError):
        pass
    if len(text) <= MAX_LITERAL_CHARS and text[0] in "{[(":
        try:
            return ast.literal_eval(text), "python"
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            pass
    return None


_WORDS = {"True": "true", "False": "false", "None": "null", "nan": "NaN", "NaN": "NaN", "inf": "Infinity"}
_WORDS |= {"Infinity": "Infinity", "true": "true", "false": "false", "null": "null", "none": "null"}


def _relax(s: str) -> str:
    """Pseudo-JSON -> JSON: single quotes, Python words, tuples, unquoted keys, trailing commas, comments."""
    out: list[str] = []
    i, n = 0, len(s)
    while i < n:
        ch = s[i]
        if ch == '"':
            j = i + 1
            while j < n and s[j] != '"':
                j += 2 if s[j] == "\\" else 1
            out.append(s[i : j + 1])
            i = j + 1
        elif ch == "'" and _opens_single(s, i):
            j, buf = i + 1, []
            while j < n and not (s[j] == "'" and _closes_single(s, j)):
                if s[j] == "\\" and j + 1 < n:
                    buf.append(s[j + 1] if s[j + 1] in "'\\" else s[j : j + 2])
                    j += 2
                    continue
                buf.append(s[j])
                j += 1
            out.append(json.dumps("".join(buf)))
            i = j + 1
        elif ch == "/" and s.startswith("//", i) or ch == "#":
            while i < n and s[i] != "\n":
                i += 1
        elif ch.isalpha() or ch == "_":
            j = i
            while j < n and (s[j].isalnum() or s[j] == "_"):
                j += 1
            word = s[i:j]
            k = j
            while k < n and s[k] in " \t":
                k += 1
            if word in _WORDS:
                out.append(_WORDS[word])
            elif k < n and s[k] == ":":
                out.append(json.dumps(word))
            else:
                out.append(word)
            i = j
        elif ch == ",":
            k = i + 1
            while k < n and s[k] in " \t\r\n":
                k += 1
            if k >= n or s[k] not in "}])":
                out.append(ch)
            i += 1
        else:
            out.append({"(": "[", ")": "]"}.get(ch, ch))
            i += 1
    return "".join(out)


# ------------------------------------------------------------------------------------------ small helpers


def _norm_key(k: Any) -> str:
    return re.sub(r"[\s\-]+", "_", str(k).strip().lower())


def _first(keys: dict[str, Any], names: tuple[str, ...]) -> Any:
    return next((keys[n] for n in names if n in keys), None)


def _numberish(v: Any) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, int | float):
        return True
    return isinstance(v, str) and (
        _NUM_FULL_RE.fullmatch(v) is not None or _NONFINITE_RE.fullmatch(v) is not None
    )


def _to_float(v: Any) -> float | None:
    """A coordinate from a number or a number-like string ("12", "12.5px", "nan"); None otherwise."""
    if isinstance(v, bool):
        return None
    if isinstance(v, int | float):
        return float(v)
    if isinstance(v, str):
        m = _NUM_FULL_RE.fullmatch(v)
        if m is not None:
            return float(m.group(1))
        if _NONFINITE_RE.fullmatch(v):
            return float(v.strip().lower().replace("infinity", "inf"))
    return None


def _float_or_none(v: Any) -> float | None:
    f = _to_float(v)
    return f if f is not None and math.isfinite(f) else None


def _bool_like(v: Any) -> bool | None:
    if isinstance(v, bool):
        return v
    if isinstance(v, str):
        t = v.strip().lower()
        if t in ("true", "yes", "1", "found"):
            return True
        if t in ("false", "no", "0", "not found", "none"):
            return False
    if isinstance(v, int | float) and v in (0, 1):
        return bool(v)
    return None


def _field(v: Any) -> str:
    if v is None:
        return ""
    return (v if isinstance(v, str) else _safe_str(v)).strip()[:MAX_FIELD_CHARS]


def _safe_str(v: Any) -> str:
    try:
        return str(v)
    except Exception:
        return f"<unprintable {type(v).__name__}>"


def _one_line(text: str) -> str:
    return " ".join(text.split())
