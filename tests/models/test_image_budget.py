"""Views sent at a pixel budget: exact box-frame conversion through a server, several budgets."""

from __future__ import annotations

import numpy as np
import pytest

from realm.models import OpenAIGrounder
from realm.models._accounting import QueryAccounting
from realm.models._frames import QWEN_FACTOR, BoxFrame, smart_resize
from realm.sim._server import LatencyConfig, LatencyServer, ServerConfig, format_answer

BOX = (61.0, 47.0, 233.0, 191.0)
"""The white box drawn in the original image (XYXY pixels)."""


def box_finder(image: np.ndarray, text: str) -> str:
    """A 'model' that boxes the bright pixels of the image exactly as it received it (its own frame:
    absolute pixels of that image, as Qwen2.5-VL answers)."""
    ys, xs = np.nonzero(image.mean(axis=2) > 127.5)
    return format_answer(
        BoxFrame.QWEN25,
        (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1),
        "box",
        "box",
        "the bright rectangle",
    )


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
@pytest.mark.parametrize("budget_tokens", [48, 200, 1280])
def test_box_drawn_in_the_original_comes_back_at_every_budget(budget_tokens: int, fmt: str):
    h, w = 301, 417
    img = np.zeros((h, w, 3), np.uint8)
    x0, y0, x1, y1 = (int(v) for v in BOX)
    img[y0:y1, x0:x1] = 255
    max_pixels = QWEN_FACTOR * QWEN_FACTOR * budget_tokens
    cfg = ServerConfig(model="qwen2.5-vl-7b", latency=LatencyConfig(latency_s=0.0, jitter=0.0, tail_rate=0.0))
    with LatencyServer(box_finder, cfg) as server:
        grounder = OpenAIGrounder(server.base_url, "qwen2.5-vl-7b", max_pixels=max_pixels, image_format=fmt)
        acc = QueryAccounting()
        with acc.activate():
            g = grounder.ground(img, "the white box")
    sh, sw = smart_resize(h, w, max_pixels=max_pixels)
    assert sw % QWEN_FACTOR == 0 and sh % QWEN_FACTOR == 0 and sw * sh <= max_pixels
    assert g.extra["input_wh"] == [sw, sh] and g.found
    # the resampled edge lands within one pixel of the sent image (interpolation + rounding to whole
    # pixels): one sent pixel is w / sw original pixels
    tol = 1.0 * max(w / sw, h / sh) + 1e-6
    assert np.allclose(g.box_xyxy, BOX, atol=tol), (g.box_xyxy, BOX, tol)
    (c,) = acc.calls
    assert c.image_wh == (sw, sh) and c.orig_wh == (w, h) and c.image_bytes > 0
    assert c.prompt_tokens == g.extra["usage"]["prompt_tokens"]
    assert c.prompt_tokens - (sw // 28) * (sh // 28) - 2 > 0  # the text's tokens on top of the image's
