"""Where the viewer looks after a query (:func:`realm.view._focus.best_view`)."""

from __future__ import annotations

import numpy as np
from _blobs import three_blobs

from realm.render import render_id_map
from realm.scene import Cameras, GaussianScene
from realm.scene._cameras import look_at
from realm.view._focus import best_view


def _scene() -> GaussianScene:
    """Three blobs along x (segments 1, 2, 3); segment 3 is the target."""
    return three_blobs(80, scale=0.08, opacity_logit=5.0)


def _cameras(eyes, targets, w: int = 160, h: int = 120) -> Cameras:
    w2c = np.stack(
        [look_at(np.array(e, float), np.array(t, float)) for e, t in zip(eyes, targets, strict=True)]
    )
    return Cameras(world_to_cam=w2c, fx=130.0, fy=130.0, cx=w / 2, cy=h / 2, width=w, height=h)


def _shares(scene: GaussianScene, cams: Cameras, target: int) -> np.ndarray:
    """Share of each camera's full-size frame in which ``target`` is the front-most segment."""
    ids = render_id_map(scene, cams, scene.attributes["instance_id"].long(), background=0)
    return (ids == target).float().mean(dim=(1, 2)).numpy()


def test_best_view_is_the_camera_where_the_target_covers_most_of_the_frame():
    scene = _scene()
    target = scene.attributes["instance_id"] == 3
    cams = _cameras(
        [
            (0.0, -3.0, 0.0),  # the whole row: the target small at the side
            (-3.0, 0.0, 0.0),  # along the row from the far end: the target behind the other two
            (0.8, -1.6, 0.3),  # close to the target
            (0.0, 3.0, 0.5),  # the row from behind, farther away
            (0.0, -3.0, 0.0),  # looking away from everything
        ],
        [(0, 0, 0), (0.8, 0, 0), (0.8, 0, 0), (0, 0, 0), (0, -6.0, 0)],
    )
    shares = _shares(scene, cams, 3)
    got = best_view(scene, cams, target.numpy())
    assert got == int(np.argmax(shares)) == 2, shares
    # a shortlist by the unoccluded footprint keeps the close camera (and drops the one looking away)
    assert best_view(scene, cams, target.numpy(), shortlist=2) == 2
    # without the close camera: one of the two that see the row from the side (their shares differ by
    # 0.3 % of the frame, below what the centres' depth test resolves), never the end-on one
    assert best_view(scene, cams[[0, 1, 3, 4]], target.numpy(), shortlist=2) in (0, 2)
    # occlusion counts: from the row's far end every target centre is in the frame, but the target is
    # mostly hidden, so the camera that sees the whole row from the side wins over it
    side_or_end = cams[[0, 1]]
    assert best_view(scene, side_or_end, target) == int(np.argmax(_shares(scene, side_or_end, 3)))
    assert _shares(scene, cams[[1]], 3)[0] < _shares(scene, cams[[0]], 3)[0]


def test_best_view_none_without_a_visible_target():
    scene = _scene()
    cams = _cameras([(0.0, -3.0, 0.0)], [(0, -6.0, 0)])  # looks away
    assert best_view(scene, cams, (scene.attributes["instance_id"] == 3).numpy()) is None
    assert best_view(scene, _cameras([(0.0, -3.0, 0.0)], [(0, 0, 0)]), np.zeros(len(scene), bool)) is None
