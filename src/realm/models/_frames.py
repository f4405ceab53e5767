"""Box coordinate frames of multimodal LLMs, in one tested place.

Every grounding model answers boxes in its own frame. realm always works in XYXY pixels of the
ORIGINAL image (continuous coordinates, x right, y down, see :mod:`realm.models._types`); this module
converts between the two and picks the size an image is resized to before it is sent.

Frames (``values`` are the four numbers the model writes, in the model's order):

- ``"qwen2.5"``: ``[x1, y1, x2, y2]`` absolute pixels of the model's resized input. The view is
  resized to :func:`smart_resize` size (multiples of 28 within a pixel budget, the algorithm of
  Qwen2.5-VL's image processor) BEFORE sending, so the server's own resize is a no-op and the frame
  is known.
- ``"norm1000"``: ``[x1, y1, x2, y2]`` in 0-1000 of the width / height (Qwen2-VL, Qwen3-VL, InternVL).
- ``"gemini"``: ``[ymin, xmin, ymax, xmax]`` in 0-1000 (Gemini's ``box_2d``).
- ``"pixels"``: ``[x1, y1, x2, y2]`` absolute pixels of the image as sent (GPT-4o style); the image is
  sent at its original size unless it exceeds the pixel budget, so usually these are original pixels.
- ``"norm1"``: ``[x1, y1, x2, y2]`` as 0-1 fractions of the width / height.

Pixel budget of a sent view (:func:`model_input_size`; ``min_pixels`` / ``max_pixels`` of
:class:`~realm.models.OpenAIGrounderConfig`):

- Qwen2.5-VL (``qwen2.5``): :func:`smart_resize`, both sides multiples of 28 (patch 14 x merge 2), the
  area within ``[min_pixels, max_pixels]``, default ``max_pixels = 1280 * 28 * 28`` (1280 visual tokens,
  ~1 MP; :func:`qwen_image_tokens` counts them). realm's views are at most ``render_max_side`` (640)
  pixels long, 640x480 becoming 644x476: 391 tokens. Serve the model with the same budget
  (``--mm-processor-kwargs '{"max_pixels": ...}'`` in vLLM) so that the server's resize is a no-op and
  the answer's pixel frame is the one realm sent.
- every other frame: the view as rendered, or uniformly downscaled to ``max_pixels`` (never upscaled);
  normalised frames do not depend on the size.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from enum import StrEnum

from realm.errors import ConfigError

WH = tuple[int, int]

QWEN_FACTOR = 28
"""Qwen2(.5)-VL patch size (14) times spatial merge size (2): resized sides are multiples of this."""
QWEN_MIN_PIXELS = 56 * 56
"""Qwen2(.5)-VL image processor's default lower pixel budget."""
QWEN_MAX_PIXELS = 28 * 28 * 1280
"""Default upper pixel budget of a sent view (1280 visual tokens of 28x28 pixels; ~1 MP)."""
MAX_ASPECT_RATIO = 200.0
"""Qwen's image processor refuses images more elongated than this."""
NORM_SCALE = 1000.0
"""Range of the normalised integer frames (``norm1000``, ``gemini``)."""


class BoxFrame(StrEnum):
    """The coordinate frame a model writes boxes in (see the module docstring)."""

    QWEN25 = "qwen2.5"
    NORM1000 = "norm1000"
    GEMINI = "gemini"
    PIXELS = "pixels"
    NORM1 = "norm1"


# (pattern on the lower-cased model name, frame); first match wins, so qwen2.5 precedes qwen2.
_MODEL_PATTERNS: tuple[tuple[re.Pattern[str], BoxFrame], ...] = (
    (re.compile(r"qwen[-_ ]?2[._-]?5"), BoxFrame.QWEN25),
    (re.compile(r"qwen[-_ ]?[23][-_ ]?vl|internvl|intern[-_]vl"), BoxFrame.NORM1000),
    (re.compile(r"gemini"), BoxFrame.GEMINI),
)


def parse_frame(frame: BoxFrame | str) -> BoxFrame:
    """A :class:`BoxFrame` from itself or its name; :class:`ConfigError` naming the value otherwise."""
    if isinstance(frame, BoxFrame):
        return frame
    try:
        return BoxFrame(str(frame).strip().lower())
    except ValueError:
        names = ", ".join(f.value for f in BoxFrame)
        raise ConfigError(f"unknown box frame {frame!r}: expected one of {names}") from None


def frame_for_model(model_name: str, override: BoxFrame | str | None = None) -> BoxFrame:
    """The box frame of ``model_name``: ``override`` when given, else a default by name pattern.

    qwen2.5 -> ``qwen2.5``; qwen2-vl / qwen3-vl / internvl -> ``norm1000``; gemini -> ``gemini``;
    anything else -> ``pixels``.
    """
    if override is not None:
        return parse_frame(override)
    name = model_name.lower()
    for pattern, frame in _MODEL_PATTERNS:
        if pattern.search(name):
            return frame
    return BoxFrame.PIXELS


def smart_resize(
    height: int,
    width: int,
    *,
    factor: int = QWEN_FACTOR,
    min_pixels: int = QWEN_MIN_PIXELS,
    max_pixels: int = QWEN_MAX_PIXELS,
) -> tuple[int, int]:
    """``(height, width)`` Qwen2(.5)-VL's image processor resizes an image to (same algorithm).

    Both sides become multiples of ``factor``, the area lands in ``[min_pixels, max_pixels]`` (up to
    one ``factor`` row/column for extremely elongated images) and the aspect ratio is kept as closely
    as rounding to ``factor`` allows. Note the (height, width) order, as in Qwen's code.
    """
    if height < 1 or width < 1:
        raise ConfigError(f"image size {width}x{height} (WxH) must be positive")
    if not 0 < min_pixels <= max_pixels:
        raise ConfigError(
            f"pixel budget min_pixels={min_pixels} max_pixels={max_pixels} is not 0 < min <= max"
        )
    if max(height, width) / min(height, width) > MAX_ASPECT_RATIO:
        raise ConfigError(f"image size {width}x{height} (WxH) is more elongated than {MAX_ASPECT_RATIO:g}:1")
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def qwen_image_tokens(input_wh: WH, *, factor: int = QWEN_FACTOR) -> int:
    """Visual tokens Qwen2(.5)-VL spends on an image of ``input_wh`` (already at its :func:`smart_resize`
    size): one per ``factor`` x ``factor`` patch, vision start/end tokens not included."""
    return (int(input_wh[0]) // factor) * (int(input_wh[1]) // factor)


def model_input_size(
    orig_wh: WH,
    frame: BoxFrame | str,
    *,
    min_pixels: int = QWEN_MIN_PIXELS,
    max_pixels: int = QWEN_MAX_PIXELS,
    factor: int = QWEN_FACTOR,
) -> WH:
    """``(width, height)`` an image of ``orig_wh`` is resized to before it is sent to a model.

    ``qwen2.5``: :func:`smart_resize`. Other frames: the original size, or, above ``max_pixels``, a
    uniform downscale to fit the budget (never an upscale).
    """
    frame = parse_frame(frame)
    w, h = int(orig_wh[0]), int(orig_wh[1])
    if frame is BoxFrame.QWEN25:
        rh, rw = smart_resize(h, w, factor=factor, min_pixels=min_pixels, max_pixels=max_pixels)
        return rw, rh
    if w < 1 or h < 1:
        raise ConfigError(f"image size {w}x{h} (WxH) must be positive")
    if w * h <= max_pixels:
        return w, h
    s = math.sqrt(max_pixels / (w * h))
    return max(1, math.floor(w * s)), max(1, math.floor(h * s))


def _scales(frame: BoxFrame, orig_wh: WH, input_wh: WH) -> tuple[float, float]:
    """(sx, sy): model value = original pixel * s, for x and y."""
    ow, oh = float(orig_wh[0]), float(orig_wh[1])
    if frame in (BoxFrame.QWEN25, BoxFrame.PIXELS):
        return float(input_wh[0]) / ow, float(input_wh[1]) / oh
    if frame in (BoxFrame.NORM1000, BoxFrame.GEMINI):
        return NORM_SCALE / ow, NORM_SCALE / oh
    return 1.0 / ow, 1.0 / oh  # NORM1


def frame_extent(frame: BoxFrame | str, input_wh: WH) -> tuple[float, float]:
    """The largest (x, y) value a box in ``frame`` can have (the image's far corner), in x/y order."""
    frame = parse_frame(frame)
    if frame in (BoxFrame.QWEN25, BoxFrame.PIXELS):
        return float(input_wh[0]), float(input_wh[1])
    if frame is BoxFrame.NORM1:
        return 1.0, 1.0
    return NORM_SCALE, NORM_SCALE


def to_model_frame(
    box_xyxy_orig: Sequence[float], frame: BoxFrame | str, orig_wh: WH, input_wh: WH
) -> tuple[float, float, float, float]:
    """XYXY original-image pixels -> the four values a model in ``frame`` writes (model order, floats).

    ``orig_wh``: (width, height) of the original image; ``input_wh``: (width, height) sent to the model.
    """
    frame = parse_frame(frame)
    assert len(box_xyxy_orig) == 4, box_xyxy_orig
    x0, y0, x1, y1 = (float(v) for v in box_xyxy_orig)
    sx, sy = _scales(frame, orig_wh, input_wh)
    if frame is BoxFrame.GEMINI:
        return y0 * sy, x0 * sx, y1 * sy, x1 * sx
    return x0 * sx, y0 * sy, x1 * sx, y1 * sy


def from_model_frame(
    values: Sequence[float], frame: BoxFrame | str, orig_wh: WH, input_wh: WH
) -> tuple[float, float, float, float]:
    """The four values a model in ``frame`` wrote -> XYXY original-image pixels (neither sorted nor clipped).

    Inverse of :func:`to_model_frame`.
    """
    frame = parse_frame(frame)
    assert len(values) == 4, values
    a, b, c, d = (float(v) for v in values)
    sx, sy = _scales(frame, orig_wh, input_wh)
    if frame is BoxFrame.GEMINI:
        return b / sx, a / sy, d / sx, c / sy
    return a / sx, b / sy, c / sx, d / sy
