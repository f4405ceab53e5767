"""The viewer's panels on viser: render mode, training cameras, query, selection, edits, output.

Every callback runs through :meth:`Gui.safe`, which shows an error in the panel instead of raising,
so a failing request (an MLLM server down, a bad key, an empty selection) never stops the server.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from realm.view._render import RENDER_MODES, up_direction, view_of_camera

QUERY_STAGES = (
    "global views",
    "global grounding (MLLM)",
    "global masks",
    "verification close-ups (MLLM)",
    "local views",
    "local grounding (MLLM)",
    "local masks",
    "refinement",
)
"""The agent's stages in order, for the progress bar."""

TARGET_CHOICES = ("one", "many", "auto")
"""The "targets" control: one object, every object the sentence names (or not found), or 'many' when
the sentence asks for several (``realm.Agent.query``'s ``targets``)."""


class Gui:
    """The panels of one :class:`realm.view._server.Viewer` (shared by every tab)."""

    def __init__(self, viewer: Any):
        self.viewer = viewer
        self.server = viewer.server
        self.answer: Any = None
        self.query_busy = threading.Event()
        self.frustums: list[Any] = []
        gui = self.server.gui
        cams = viewer.cameras

        with gui.add_folder("View"):
            self.mode = gui.add_dropdown("render mode", list(RENDER_MODES), initial_value="RGB + selection")
            names = list(cams.names) if len(cams) else ["(no cameras)"]
            self.view_pick = gui.add_dropdown("training view", names, initial_value=names[0])
            self.goto = gui.add_button("go to view", disabled=len(cams) == 0)
            self.show_cams = gui.add_checkbox("show cameras", True)
        with gui.add_folder("Query"):
            self.query = gui.add_text("query", "", disabled=viewer.agent_specs is None)
            self.targets = gui.add_dropdown(
                "targets", list(TARGET_CHOICES), initial_value="one", disabled=viewer.agent_specs is None
            )
            self.ground = gui.add_button("ground", disabled=viewer.agent_specs is None)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.answer_md = gui.add_markdown(
                "Type a sentence and press **ground**."
                if viewer.agent_specs is not None
                else "Queries need `--field` and `--mllm`; click or ctrl-drag to select instead."
            )
        with gui.add_folder("Selection"):
            self.selection_md = gui.add_markdown("Nothing selected. Click an object (shift-click adds).")
            self.clear = gui.add_button("clear selection")
            self.export = gui.add_button("export selection")
        with gui.add_folder("Edit"):
            self.remove = gui.add_button("remove")
            self.colour = gui.add_rgb("colour", (230, 180, 40))
            self.recolour = gui.add_button("recolour")
            self.style_text = gui.add_text("style", "make it gold")
            self.style = gui.add_button("apply style")
            self.undo = gui.add_button("undo")
            self.discard = gui.add_button("discard edits")
            self.save = gui.add_button("save")
            self.edits_md = gui.add_markdown("No pending edit.")
        self.status_md = gui.add_markdown("")

        self.mode.on_update(self.safe(self._on_mode))
        self.show_cams.on_update(self.safe(lambda ev: self._show_frustums(self.show_cams.value)))
        self.goto.on_click(
            self.safe(lambda ev: self.go_to_view(ev.client, names.index(self.view_pick.value)))
        )
        self.ground.on_click(
            self.safe(lambda ev: self.start_query(self.query.value, targets=self.targets.value))
        )
        self.clear.on_click(self.safe(lambda ev: self._state_call(self.viewer.state.clear)))
        self.export.on_click(self.safe(self._on_export))
        self.remove.on_click(self.safe(lambda ev: self._state_call(self.viewer.state.preview_remove)))
        self.recolour.on_click(
            self.safe(
                lambda ev: self._state_call(
                    lambda: self.viewer.state.preview_recolour(tuple(c / 255.0 for c in self.colour.value))
                )
            )
        )
        self.style.on_click(
            self.safe(
                lambda ev: self._state_call(lambda: self.viewer.state.preview_style(self.style_text.value))
            )
        )
        self.undo.on_click(self.safe(lambda ev: self._state_call(self.viewer.state.undo)))
        self.discard.on_click(self.safe(lambda ev: self._state_call(self.viewer.state.discard)))
        self.save.on_click(self.safe(self._on_save))

        scene = self.server.scene
        scene.set_up_direction(tuple(up_direction(cams)))
        scene.on_click()(self.safe(lambda ev: self._on_click(ev, add=False)))
        scene.on_click(modifier="shift")(self.safe(lambda ev: self._on_click(ev, add=True)))
        scene.on_rect_select(modifier="cmd/ctrl")(self.safe(lambda ev: self._on_box(ev, add=False)))
        scene.on_rect_select(modifier="cmd/ctrl+shift")(self.safe(lambda ev: self._on_box(ev, add=True)))
        self._add_frustums()

    # ------------------------------------------------------------------ plumbing
    def safe(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def run(*args: Any) -> None:
            try:
                fn(*args)
            except Exception as e:
                client = getattr(args[0], "client", None) if args else None
                self.show_error(e, client=client)

        return run

    def show_error(self, error: BaseException, *, client: Any = None) -> None:
        msg = str(error).splitlines()[0] if str(error) else type(error).__name__
        try:
            self.status_md.content = f"**error:** {_md(msg)}"
        except Exception:
            pass

    def _status(self, text: str) -> None:
        self.status_md.content = text

    def _state_call(self, fn: Callable[[], Any]) -> None:
        fn()
        self.refresh()

    def refresh(self) -> None:
        """Panels from the state, then redraw every tab."""
        st = self.viewer.state
        n = int(st.selection.sum())
        segs = st.selected_segments()
        if n == 0:
            self.selection_md.content = "Nothing selected. Click an object (shift-click adds)."
        else:
            ids = f"; segments {', '.join(map(str, segs[:12]))}" if segs else ""
            self.selection_md.content = f"**{n}** Gaussians selected{ids}."
        if st.edits:
            lines = [
                f"{i + 1}. {_describe(e)} ({int(e.mask.sum())} Gaussians)" for i, e in enumerate(st.edits)
            ]
            self.edits_md.content = "Pending (preview; **save** writes them):\n\n" + "\n".join(lines)
        else:
            self.edits_md.content = "No pending edit."
        self._status("")
        self.viewer.redraw()

    def on_connect(self, client: Any) -> None:
        if len(self.viewer.cameras):
            self.go_to_view(client, 0)

    # ------------------------------------------------------------------ view
    def _on_mode(self, _ev: Any) -> None:
        mode = RENDER_MODES[self.mode.value]
        for r in self.viewer.renderers.values():
            r.mode = mode
        self.viewer.redraw()

    def go_to_view(self, client: Any, i: int) -> None:
        wxyz, pos, fov, _aspect = view_of_camera(self.viewer.cameras, i)
        with client.atomic():
            client.camera.fov = fov
            client.camera.position = pos
            client.camera.up_direction = -np.asarray(self.viewer.cameras.cam_to_world[i][:3, 1])
            client.camera.wxyz = wxyz

    def _show_frustums(self, on: bool) -> None:
        for h in self.frustums:
            h.visible = on

    def _add_frustums(self) -> None:
        from realm.view._server import centres_extent

        cams = self.viewer.cameras
        if len(cams) == 0:
            return
        idx = np.unique(
            np.linspace(0, len(cams) - 1, min(len(cams), self.viewer.cfg.max_frustums)).round().astype(int)
        )
        scale = self.viewer.cfg.frustum_scale * centres_extent(cams, self.viewer.scene)
        for i in idx:
            wxyz, pos, fov, aspect = view_of_camera(cams, int(i))
            h = self.server.scene.add_camera_frustum(
                f"/cameras/{i:05d}",
                fov,
                aspect,
                scale=scale,
                thickness=self.viewer.cfg.frustum_line_px,
                thickness_units="screen",
                wxyz=wxyz,
                position=pos,
                color=(90, 160, 255),
            )
            h.on_click(self.safe(lambda ev, i=int(i): self.go_to_view(ev.client, i)))
            self.frustums.append(h)

    # ------------------------------------------------------------------ picking
    def _renderer(self, client: Any):
        r = self.viewer.renderers.get(client.client_id)
        if r is None or r.last_frame is None:
            raise RuntimeError("no frame drawn yet for this tab")
        return r

    def _on_click(self, ev: Any, *, add: bool) -> None:
        r = self._renderer(ev.client)
        seg = self.viewer.pick(r.last_frame.camera, ev.screen_pos)
        self.viewer.state.click(seg, add=add)
        self.refresh()

    def _on_box(self, ev: Any, *, add: bool) -> None:
        r = self._renderer(ev.client)
        mask = self.viewer.box_mask(r.last_frame.camera, ev.screen_min, ev.screen_max)
        self.viewer.state.select(mask, add=add)
        self.refresh()

    # ------------------------------------------------------------------ query
    def start_query(self, text: str, *, targets: str = "one") -> None:
        """Run ``text`` in a worker thread; the panel shows its stages, then the answer. ``targets``:
        'one' object, 'many' (every object the sentence names, or not found) or 'auto'."""
        text = text.strip()
        if not text:
            raise ValueError("the query is empty")
        if targets not in TARGET_CHOICES:
            raise ValueError(f"targets {targets!r} is not one of {', '.join(TARGET_CHOICES)}")
        if self.query_busy.is_set():
            raise RuntimeError("a query is already running")
        self.query_busy.set()
        self.ground.disabled = True
        self.progress.visible, self.progress.value = True, 0.0
        self.answer_md.content = f"Grounding *{_md(text)}* ..."
        threading.Thread(
            target=self._run_query, args=(text, targets), daemon=True, name="realm-view-query"
        ).start()

    def _on_stage(self, stage: str) -> None:
        base = stage.split(" (")[0]
        done = [i for i, s in enumerate(QUERY_STAGES) if s.split(" (")[0] == base]
        if done:
            self.progress.value = 100.0 * (done[0] + 0.5) / len(QUERY_STAGES)
        self.answer_md.content = f"Grounding ... *{_md(stage)}*"

    def _run_query(self, text: str, targets: str = "one") -> None:
        from realm.view._query import ask

        t0 = time.perf_counter()
        try:
            ans = ask(self.viewer.agent(), text, on_stage=self._on_stage, targets=targets)
            self.answer = ans
            if ans.found:  # a multi-target answer selects the union of its targets
                self.viewer.state.select(ans.mask3d)
            self.answer_md.content = _answer_md(ans, time.perf_counter() - t0)
            self.refresh()
        except Exception as e:
            self.answer_md.content = (
                f"**The query failed:** {_md(str(e).splitlines()[0] if str(e) else type(e).__name__)}"
            )
        finally:
            self.progress.visible = False
            self.ground.disabled = False
            self.query_busy.clear()

    # ------------------------------------------------------------------ output
    def _on_save(self, _ev: Any) -> None:
        v = self.viewer
        out = v.output_path("edit")
        outputs = v.state.save(
            out,
            cameras=v.cameras if len(v.cameras) else None,
            extra_record={"inputs": {"scene_path": str(v.root)}, "target": {"kind": "viewer selection"}},
            views=v.cfg.save_views,
            resolution=v.cfg.save_resolution,
            render_kw={"backend": v.cfg.render.backend},
        )
        self._status(f"saved `{outputs.ply}`")

    def _on_export(self, _ev: Any) -> None:
        path = self.viewer.state.export_selection(self.viewer.output_path("selection", ".ply"))
        self._status(f"exported `{path}`")


def _md(text: str) -> str:
    """Text safe inside markdown (no markup from a model's reply)."""
    return "".join("\\" + c if c in "\\`*_[]<>#|" else c for c in text)


def _describe(e: Any) -> str:
    if e.op == "recolour":
        return "recolour to #" + "".join(f"{round(c * 255):02x}" for c in e.rgb)
    if e.op == "style":
        return f"style: {e.instruction}"
    return "remove"


def _answer_md(ans: Any, seconds: float) -> str:
    if not ans.found:
        return f"**Not found.** {_md(ans.message or 'no view showed the object')} ({seconds:.1f} s)"
    votes = ", ".join(f"id {k}: {v}" for k, v in sorted(ans.votes.items(), key=lambda kv: -kv[1]))
    total = int(ans.mask3d.sum())
    if ans.mode == "many":  # every target: label, votes of the views showing it, explanation
        n = len(ans.targets)
        lines = [f"**{n} target{'s' if n != 1 else ''}**, {total} Gaussians in all ({seconds:.1f} s)", ""]
        lines += [
            f"{i + 1}. **{_md(t.label or 'object')}**: id {t.id}, {t.gaussians} Gaussians, votes {t.votes} "
            f"of {t.shown} views showing it." + (f" {_md(t.explanation)}" if t.explanation else "")
            for i, t in enumerate(ans.targets)
        ]
    else:
        lines = [
            f"**{_md(ans.label or 'object')}**: id {ans.target_id}, {total} Gaussians ({seconds:.1f} s)",
            "",
            _md(ans.explanation) if ans.explanation else "",
        ]
    lines += ["", f"Votes per view: {votes}"]
    if ans.simulated:
        lines += ["", "*Simulated 2D models (evaluation tools reading ground truth).*"]
    return "\n".join(lines)


def build_gui(viewer: Any) -> Gui:
    return Gui(viewer)
