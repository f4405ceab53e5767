"""``realm view``: an interactive web viewer (viser) to ask, see, pick and edit a 3DGS scene.

* :class:`Viewer` -- the server: one render loop per browser tab, the panels, the query agent.
* :class:`ViewerState` -- the GUI-free state machine (selection, previewed edits, save), testable alone.
* :func:`render_frame`, :func:`camera_from_view` -- the render callback, separate from the GUI.
"""

from realm.view._render import RenderConfig, camera_from_view, render_frame
from realm.view._server import Viewer, ViewerConfig
from realm.view._state import PendingEdit, ViewerState

__all__ = [
    "PendingEdit",
    "RenderConfig",
    "Viewer",
    "ViewerConfig",
    "ViewerState",
    "camera_from_view",
    "render_frame",
]
