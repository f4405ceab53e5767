"""Renders of the agent's views kept per field: RGB and field id map by camera, computed once.

A query renders the same training views again and again: the cluster representatives of the global
stage (at the camera resolution) and those that see the target again for the local stage (at
``QueryConfig.local_scale``); close-ups are placed from the target's Gaussians, so a target asked again
gets the same cameras. Renders depend only on the scene, the field and the camera (and the id-map
opacity cut), so :class:`ViewCache` keeps them by the camera's exact values: a view rendered once is
never rendered again for that field. :meth:`QueryEngine.prepare
<realm.agent._query.QueryEngine.prepare>` fills it with every training view a query can ask (the
candidates at both scales) once per field, so a query renders at most its close-ups.

A cached view is exactly the render it replaces (the same arrays), so results do not change.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from realm.scene import Cameras

DEFAULT_MAX_BYTES = 512 << 20
"""What a cache holds at most (512 MiB: about 250 views of 640x480, RGB and int32 ids, against the 48
that :meth:`QueryEngine.prepare` renders for 24 candidates); beyond it the least recently used
views go first."""


def view_key(cams: Cameras, i: int, min_alpha: float) -> bytes:
    """The exact identity of camera ``i``'s render: its pose, intrinsics, size and the id-map cut."""
    parts = [
        np.ascontiguousarray(cams.world_to_cam[i], np.float64),
        np.array(
            [cams.fx[i], cams.fy[i], cams.cx[i], cams.cy[i], cams.width[i], cams.height[i], min_alpha],
            np.float64,
        ),
    ]
    return b"".join(p.tobytes() for p in parts)


class ViewCache:
    """RGB (H, W, 3) uint8 and id map (H, W) int32 per camera key (:func:`view_key`), thread-safe (the
    query's preparation thread renders too). The arrays are shared, never copied: do not write to them."""

    def __init__(self, *, max_bytes: int = DEFAULT_MAX_BYTES):
        self.max_bytes = max_bytes
        self._views: OrderedDict[bytes, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        """Views answered from the cache."""
        self.misses = 0
        """Views looked up and not found (then rendered)."""

    def __len__(self) -> int:
        return len(self._views)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held."""
        return self._bytes

    def lookup(self, cams: Cameras, min_alpha: float) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Per camera its (image, id map), or None when not cached."""
        out: list[tuple[np.ndarray, np.ndarray] | None] = []
        with self._lock:
            for i in range(len(cams)):
                key = view_key(cams, i, min_alpha)
                hit = self._views.get(key)
                if hit is not None:
                    self._views.move_to_end(key)  # least recently used first out
                out.append(hit)
            n_hit = sum(h is not None for h in out)
            self.hits += n_hit
            self.misses += len(out) - n_hit
        return out

    def store(self, cams: Cameras, min_alpha: float, images: list[np.ndarray], ids: list[np.ndarray]) -> None:
        """Keep camera ``i``'s ``images[i]`` and ``ids[i]`` (the least recently used views go beyond
        ``max_bytes``)."""
        with self._lock:
            for i in range(len(cams)):
                key = view_key(cams, i, min_alpha)
                if key in self._views:
                    continue
                self._views[key] = (images[i], ids[i])
                self._bytes += images[i].nbytes + ids[i].nbytes
            while self._bytes > self.max_bytes and len(self._views) > 1:
                _, (im, m) = self._views.popitem(last=False)
                self._bytes -= im.nbytes + m.nbytes

    def render(
        self,
        cams: Cameras,
        min_alpha: float,
        render_fn: Callable[[Cameras], tuple[list[np.ndarray], list[np.ndarray]]],
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """(images, id maps) of every camera of ``cams``: the cached ones as kept, the others from one
        ``render_fn`` call on just those cameras (then kept)."""
        hits = self.lookup(cams, min_alpha)
        miss = [i for i, h in enumerate(hits) if h is None]
        images = [h[0] if h is not None else np.empty(0, np.uint8) for h in hits]
        ids = [h[1] if h is not None else np.empty(0, np.int32) for h in hits]
        if miss:
            sub = cams[miss]
            new_images, new_ids = render_fn(sub)
            self.store(sub, min_alpha, new_images, new_ids)
            for j, i in enumerate(miss):
                images[i], ids[i] = new_images[j], new_ids[j]
        return images, ids
