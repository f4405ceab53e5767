"""A box segmenter that takes a set time per call, for end-to-end latency measurements (an EVALUATION TOOL).

:class:`LatencySegmenter` wraps any segmenter (realm.sim's simulated one, usually) and makes each
``segment`` call last at least ``latency_s * (1 + jitter * u)`` seconds, ``u`` uniform in [-1, 1] drawn
from ``(seed, image key, box)``: a stand-in for SAM's time on a GPU (about 50 ms per box with its image
embedding cached). Each call is recorded as a "sam" call in the active
:class:`~realm.models._accounting.QueryAccounting`.
"""

from __future__ import annotations

import time
from typing import Any

from realm.errors import ConfigError
from realm.models import BoxMask, BoxXYXY, record_call
from realm.sim._masks import seeded_rng


class LatencySegmenter:
    """``inner`` with each call taking at least ``latency_s`` (see the module docstring).

    Its name is ``inner``'s with ``+latency=...`` appended, so a simulated segmenter stays recognisable
    as one (and is still handed the view's ground truth).
    """

    records_calls = True
    """Each call is recorded into the active QueryAccounting."""

    def __init__(self, inner: Any, latency_s: float = 0.05, *, jitter: float = 0.0, seed: int = 0):
        if latency_s < 0 or not 0 <= jitter <= 1:
            raise ConfigError(
                f"LatencySegmenter: latency_s={latency_s} must be >= 0 and jitter={jitter} in [0, 1]"
            )
        self.inner = inner
        self.latency_s = float(latency_s)
        self.jitter = float(jitter)
        self.seed = int(seed)
        self.name = f"{inner.name}+latency={self.latency_s * 1000:g}ms"
        self.simulated = bool(getattr(inner, "simulated", False))
        """Forwarded from ``inner``."""

    def segment(self, image: Any, box_xyxy: BoxXYXY, *, image_key: str | None = None, **kw: Any) -> BoxMask:
        t0 = time.perf_counter()
        out = self.inner.segment(image, box_xyxy, image_key=image_key, **kw)
        u = seeded_rng(
            self.seed, "sam-latency", str(image_key), ",".join(f"{v:.3f}" for v in box_xyxy)
        ).random()
        wait = self.latency_s * (1.0 + self.jitter * (2.0 * u - 1.0)) - (time.perf_counter() - t0)
        if wait > 0:
            time.sleep(wait)
        shape = getattr(out.mask, "shape", None)
        record_call("sam", issued=t0, orig_wh=(int(shape[1]), int(shape[0])) if shape else None)
        return BoxMask(mask=out.mask, score=out.score, latency_s=time.perf_counter() - t0)

    def __repr__(self) -> str:
        return f"LatencySegmenter({self.inner!r}, latency_s={self.latency_s:g})"
