"""The viewer's GUI-free layer: the selection state machine, previewed edits, saving, and the render
callback's camera conversion (no browser)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from _blobs import three_blobs

from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene, read_ply
from realm.scene._cameras import look_at
from realm.view import ViewerState, camera_from_view, render_frame
from realm.view._render import (
    AdaptiveResolution,
    RenderConfig,
    StopDetector,
    frame_size,
    preview_index,
    view_of_camera,
)


def _scene(n_per: int = 60, seed: int = 0) -> GaussianScene:
    """Three coloured blobs (segments 1, 2, 3) along x, in front of a camera at y = -3."""
    return three_blobs(n_per, seed)


def _camera(w: int = 64, h: int = 48) -> Cameras:
    return Cameras(
        world_to_cam=look_at(np.array([0.0, -3.0, 0.0]), np.zeros(3))[None],
        fx=60.0, fy=60.0, cx=w / 2, cy=h / 2, width=w, height=h,
    )  # fmt: skip


@pytest.fixture
def state():
    s = _scene()
    return ViewerState(s, s.attributes["instance_id"].long())


def test_click_selects_shift_click_adds_second_click_removes(state):
    seg = state.segments
    state.click(2)
    assert torch.equal(state.selection, seg == 2)
    state.click(3, add=True)
    assert torch.equal(state.selection, (seg == 2) | (seg == 3))
    assert state.selected_segments() == [2, 3]
    state.click(2)  # a second click on a selected segment removes it
    assert torch.equal(state.selection, seg == 3)
    state.click(1)  # a plain click replaces
    assert torch.equal(state.selection, seg == 1)
    v = state.version
    state.click(0, add=True)  # shift-click on nothing keeps the selection
    assert torch.equal(state.selection, seg == 1) and state.version == v
    state.click(0)  # a plain click on nothing clears it
    assert not state.selection.any() and state.version > v


def test_preview_changes_nothing_until_save_and_keeps_untouched_gaussians_bit_identical(state, tmp_path):
    orig = state.original
    before = {k: getattr(orig, k).clone() for k in ("means", "sh", "opacity_logits")}
    with pytest.raises(ConfigError, match="nothing is selected"):
        state.preview_remove()
    state.click(2)
    state.preview_remove()
    state.click(3)
    state.preview_recolour((1.0, 0.0, 0.0))
    scene, sel, segs = state.display()
    assert len(scene) == len(orig) - 60 and int(sel.sum()) == 60 and not (segs == 2).any()
    for k, t in before.items():  # the original scene is not modified by previews
        assert torch.equal(getattr(orig, k), t)
    state.click(2)  # segment 2 is gone in the preview: removing it again is an error, not a crash
    with pytest.raises(ConfigError, match="already removed"):
        state.preview_remove()
    assert len(state.edits) == 2
    outputs = state.save(tmp_path / "edit", cameras=_camera(), views=1, resolution=32)
    edited = read_ply(outputs.ply)
    keep = (state.segments != 2).numpy()
    seg1 = (state.segments[state.segments != 2] == 1).numpy()
    for k in ("means", "sh", "opacity_logits", "quats", "log_scales"):
        a, b = getattr(edited, k).numpy(), getattr(orig, k).numpy()[keep]
        assert np.array_equal(a[seg1], b[seg1]), k  # untouched rows bit-identical, in order
    assert not np.array_equal(edited.sh.numpy()[~seg1], orig.sh.numpy()[keep][~seg1])  # recoloured
    rec = json.loads(outputs.record.read_text())
    assert rec["operation"] == "remove+style" and rec["removed_count"] == 60 and rec["modified_count"] == 60
    assert len(rec["steps"]) == 2
    state.undo()
    assert len(state.edits) == 1 and len(state.display()[0]) == len(orig) - 60
    state.discard()
    assert state.preview is None and len(state.display()[0]) == len(orig)
    with pytest.raises(ConfigError, match="no edit to save"):
        state.save(tmp_path / "again", cameras=None)


def test_style_text_and_export_selection(state, tmp_path):
    state.click(1)
    with pytest.raises(ConfigError, match="names no known colour"):
        state.preview_style("make it fancy")
    assert state.edits == []  # a failed preview leaves the state as it was
    state.preview_style("make it gold")
    assert state.preview.record["steps"][0]["spec"]["words"] == ["gold"]
    path = state.export_selection(tmp_path / "sel.ply")
    part = read_ply(path)
    assert torch.equal(part.means, state.original.means[state.segments == 1])


def test_camera_round_trip_and_render_modes():
    cam = _camera()
    wxyz, pos, fov, aspect = view_of_camera(cam, 0)
    back = camera_from_view(wxyz, pos, fov, 64, 48)
    assert np.allclose(back.world_to_cam, cam.world_to_cam, atol=1e-9)
    assert np.allclose([back.fy[0], back.cx[0], back.cy[0]], [60.0, 32.0, 24.0]) and aspect == 64 / 48
    s = _scene()
    seg = s.attributes["instance_id"].long()
    sel = seg == 2
    plain = render_frame(s, cam, mode="rgb").image
    tinted = render_frame(s, cam, mode="selection", selection=sel).image
    ids = render_frame(s, cam, mode="identity", segments=seg).ids
    assert plain.shape == (48, 64, 3) and ids.shape == (48, 64)
    changed = np.abs(tinted.astype(int) - plain.astype(int)).sum(-1) > 30
    assert changed.any() and (ids[changed] == 2).mean() > 0.95  # the tint lies on segment 2 only
    assert (ids[ids > 0] != 2).any()
    depth = render_frame(s, cam, mode="depth").image
    assert depth.std() > 0


def test_adaptive_resolution_meets_the_budget():
    cfg = RenderConfig(max_side=640, min_side=64, frame_budget_s=0.1)
    a = AdaptiveResolution(cfg)
    for _ in range(30):  # a renderer whose time grows with pixels: 1e-6 s per pixel
        side = a.moving_side(640)
        w, h = frame_size(4 / 3, side)
        a.update(side, w * h * 1e-6)
    w, h = frame_size(4 / 3, a.moving_side(640))
    assert 0.08 < w * h * 1e-6 < 0.12
    assert frame_size(0.5, 100) == (50, 100)


def test_stop_delay_follows_the_camera_message_rate():
    cfg = RenderConfig(still_after_s=0.03, stop_gap_factor=2.0, stop_max_s=0.2)
    d = StopDetector(cfg)
    assert d.delay == 0.03  # no motion seen yet: the shortest delay
    for k in range(40):  # a drag: one message every 20 ms
        d.update(1.0 + 0.02 * k)
    assert d.delay == pytest.approx(0.04)
    d.update(5.0)  # a pause is not an interval between messages of one motion
    assert d.delay == pytest.approx(0.04)
    for k in range(40):  # a slow browser: one message every 60 ms
        d.update(6.0 + 0.06 * k)
    assert d.delay == pytest.approx(0.12)
    for k in range(40):  # intervals longer than stop_max_s are pauses: the delay stays capped
        d.update(10.0 + 0.15 * k)
    assert d.delay == pytest.approx(0.2)


def test_moving_frames_draw_the_gaussians_that_cover_the_most_screen():
    s = _scene()
    s.log_scales[:10] = float(np.log(0.5))  # ten big Gaussians
    s.opacity_logits[10:20] = -6.0  # ten nearly transparent ones
    idx = preview_index(s, 100)
    assert idx.shape == (100,) and bool((idx[1:] > idx[:-1]).all())  # scene order
    assert set(range(10)) <= set(idx.tolist()) and not set(range(10, 20)) & set(idx.tolist())
    assert preview_index(s, 0) is None and preview_index(s, len(s)) is None
    cam = _camera()
    cfg = RenderConfig(moving_gaussians=100)
    sub = s.subset(idx)
    full = render_frame(s, cam, mode="rgb", cfg=cfg).image
    thin = render_frame(sub, cam, mode="rgb", cfg=cfg).image
    assert np.abs(full.astype(int) - thin.astype(int)).mean() < 40  # a rough likeness, not the frame


def test_cli_refuses_to_write_into_the_scene_folder(tmp_path, capsys):
    pytest.importorskip("viser")
    from realm.cli import main
    from realm.scene import write_ply

    write_ply(tmp_path / "scene" / "point_cloud.ply", _scene())
    assert (
        main(["view", str(tmp_path / "scene" / "point_cloud.ply"), "--out", str(tmp_path / "scene" / "o")])
        == 1
    )
    err = capsys.readouterr().err
    assert err.startswith("realm view: error:") and "never writes there" in err
    assert not (tmp_path / "scene" / "o").exists()


@pytest.fixture
def viewer(tmp_path):
    """A served viewer of the three-blob scene (no field, cameras or MLLM), writing to tmp/out."""
    pytest.importorskip("viser")
    from realm.scene import write_ply
    from realm.view import Viewer, ViewerConfig

    write_ply(tmp_path / "scene" / "point_cloud.ply", _scene())
    v = Viewer(
        tmp_path / "scene" / "point_cloud.ply", cfg=ViewerConfig(port=0, out=tmp_path / "out"), device="cpu"
    )
    yield v
    v.close()


def test_viewer_without_field_cameras_or_mllm_reports_errors_in_the_panel(viewer, tmp_path):
    v = viewer
    assert v.url.startswith("http://127.0.0.1:") and len(v.cameras) == 0
    v.gui.safe(lambda _ev: v.gui._state_call(v.state.preview_remove))(None)  # nothing selected
    assert "error:" in v.gui.status_md.content and "nothing is selected" in v.gui.status_md.content
    v.gui.start_query("the red blob")  # no --field/--mllm: said in the panel, the server lives on
    t0 = time.monotonic()
    while v.gui.query_busy.is_set() and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    assert "query failed" in v.gui.answer_md.content and "--field" in v.gui.answer_md.content
    assert v.pick(_camera(), (0.5, 0.5)) == 2  # the scene's instance ids: the middle blob
    box = v.box_mask(_camera(), (0.45, 0.0), (0.55, 1.0))  # a box around the middle blob's centre
    seg = v.state.segments
    assert int(box.sum()) > 20 and bool((seg[box] == 2).all())
    v.state.click(2)
    v.gui._on_export(None)
    assert read_ply(next((tmp_path / "out").glob("selection_*.ply"))).num_gaussians == 60
    v.state.preview_remove()
    v.gui._on_save(None)
    rec = json.loads((tmp_path / "out" / "edit_001" / "edit.json").read_text())
    assert rec["removed_count"] == 60 and rec["target"] == {"kind": "viewer selection"}
    assert read_ply(tmp_path / "out" / "edit_001" / "edited.ply").num_gaussians == 120
    assert "saved" in v.gui.status_md.content
    assert not list((tmp_path / "scene").glob("edit*"))


def test_identity_mode_from_a_field_and_the_answer_panel_text():
    from realm.field import IdentityField
    from realm.view._gui import _answer_md
    from realm.view._query import Answer

    s = _scene()
    seg = s.attributes["instance_id"].long()
    field = IdentityField(torch.nn.functional.one_hot(seg - 1, 3).float(), 5.0 * torch.eye(3), torch.zeros(3))
    cam = _camera()
    by_field = render_frame(s, cam, mode="identity", field=field, field_features=field.features).ids
    by_ids = render_frame(s, cam, mode="identity", segments=seg).ids
    assert (by_field == by_ids).mean() > 0.97 and set(np.unique(by_field)) == {0, 1, 2, 3}
    none = Answer("the blue whale", False, np.zeros(3, bool), None, "", "", {}, "no view shows it", 1.0, True)
    assert _answer_md(none, 1.2).startswith("**Not found.** no view shows it")
    yes = Answer("the mug", True, np.ones(3, bool), 7, "mug_1", "holds coffee", {7: 3, 2: 1}, "", 1.0, True)
    text = _answer_md(yes, 1.2)
    assert "**mug\\_1**: id 7, 3 Gaussians" in text and "holds coffee" in text and "id 7: 3, id 2: 1" in text
    assert "Simulated" in text


class _SetAgent:
    """Stands in for realm.Agent: answers every query with a fixed multi-target result (segments 1
    and 3 of the three-blob scene), or "not found" for a sentence naming a whale."""

    simulated = True

    def __init__(self, segments: torch.Tensor):
        self.segments = segments.numpy()
        self.calls: list[tuple[str, str]] = []

    def query(self, sentence, *, on_stage=None, targets="one"):
        from realm.agent._set_query import SetQueryResult, SetTarget

        self.calls.append((sentence, targets))
        n = len(self.segments)
        if "whale" in sentence:
            empty = np.zeros(n, bool)
            why = "no view shows a whale"
            return SetQueryResult(
                query=sentence, found=False, target_id=None, mask3d=empty, coarse_mask3d=empty,
                absent=True, explanation=why, message=f"not found: {why}",
            )  # fmt: skip
        tg = [
            SetTarget(id=i, mask3d=self.segments == i, coarse_mask3d=self.segments == i, votes=v, shown=4,
                      label=f"blob_{i}", explanation=f"blob {i} is round")
            for i, v in ((1, 4), (3, 3))
        ]  # fmt: skip
        union = tg[0].mask3d | tg[1].mask3d
        return SetQueryResult(
            query=sentence, found=True, target_id=1, mask3d=union, coarse_mask3d=union, targets=tg,
            votes={1: 4, 3: 3, 2: 1}, explanation=tg[0].explanation,
        )  # fmt: skip


def _wait_query(gui) -> None:
    t0 = time.monotonic()
    while gui.query_busy.is_set() and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    assert not gui.query_busy.is_set()


def test_multi_target_answer_selects_every_target_and_edits_apply_to_all(viewer, tmp_path):
    v = viewer
    seg = v.state.segments
    agent = _SetAgent(seg)
    v.agent_specs, v._agent = {}, agent  # the query path with a stand-in agent
    with pytest.raises(ValueError, match="targets 'some'"):
        v.gui.start_query("the round blobs", targets="some")
    v.gui.start_query("the round blobs", targets="many")
    _wait_query(v.gui)
    assert agent.calls == [("the round blobs", "many")]
    ans = v.gui.answer
    assert ans.mode == "many" and [t.id for t in ans.targets] == [1, 3]
    assert [(t.votes, t.shown, t.gaussians) for t in ans.targets] == [(4, 4, 60), (3, 4, 60)]
    assert torch.equal(v.state.selection, (seg == 1) | (seg == 3))  # the union of the targets
    assert v.state.selected_segments() == [1, 3]
    text = v.gui.answer_md.content
    assert text.startswith("**2 targets**, 120 Gaussians in all")
    assert "1. **blob\\_1**: id 1, 60 Gaussians, votes 4 of 4 views showing it. blob 1 is round" in text
    assert "2. **blob\\_3**: id 3, 60 Gaussians, votes 3 of 4 views showing it. blob 3 is round" in text
    assert "Votes per view: id 1: 4, id 3: 3, id 2: 1" in text and "Simulated" in text
    v.gui._state_call(lambda: v.state.preview_recolour((0.0, 1.0, 0.0)))  # both targets recoloured
    assert "1. recolour to #00ff00 (120 Gaussians)" in v.gui.edits_md.content
    v.gui._state_call(v.state.preview_remove)  # ... and both removed
    scene, _sel, segs = v.state.display()
    assert len(scene) == 60 and bool((segs == 2).all())
    assert [int(e.mask.sum()) for e in v.state.edits] == [120, 120]
    v.gui._on_save(None)
    rec = json.loads((tmp_path / "out" / "edit_001" / "edit.json").read_text())
    assert rec["removed_count"] == 120 and rec["operation"] == "style+remove"
    # not found is said plainly, with the model's explanation, and the selection stays
    before = v.state.selection.clone()
    v.gui.start_query("the blue whale", targets="many")
    _wait_query(v.gui)
    assert v.gui.answer_md.content.startswith("**Not found.** no view shows a whale")
    assert not v.gui.answer.found and v.gui.answer.targets == ()
    assert torch.equal(v.state.selection, before)


class _Tab:
    """Stands in for a browser tab: a camera whose messages the test sends, and the frames sent."""

    def __init__(self, w: int, h: int):
        self.client_id, self.sent = 7, []
        self.callbacks = []
        self.camera = type("Cam", (), {})()
        self.camera.image_width, self.camera.image_height = w, h
        self.camera.on_update = self.callbacks.append
        self.scene = type("Scene", (), {})()
        self.scene.set_background_image = lambda image, **kw: self.sent.append(image.shape)

    def move(self, wxyz, position, fov) -> None:
        self.camera.wxyz, self.camera.position, self.camera.fov = wxyz, position, fov
        for fn in self.callbacks:
            fn(self.camera)


def _render_loop(viewer, cfg: RenderConfig):
    """A started render loop of ``viewer`` with ``cfg`` for a stand-in tab, and the list of the
    ``moving`` flags of the frames it draws."""
    from realm.view._server import ClientRenderer

    viewer.cfg = type(viewer.cfg)(**{**viewer.cfg.__dict__, "render": cfg})
    drawn = []
    draw = viewer.draw
    viewer.draw = lambda cam, mode, moving=False: drawn.append(moving) or draw(cam, mode, moving=moving)
    tab = _Tab(64, 48)
    r = ClientRenderer(viewer, tab)
    r.start()
    return r, tab, drawn


def test_render_loop_draws_thin_moving_frames_and_the_full_frame_right_after_a_stop(viewer):
    r, tab, drawn = _render_loop(viewer, RenderConfig(max_side=64, min_side=16, moving_gaussians=90))
    try:
        wxyz, pos, fov, _ = view_of_camera(_camera(), 0)
        for k in range(15):  # a drag: a camera message every 20 ms
            tab.move(wxyz, pos + np.array([0.01 * k, 0.0, 0.0]), fov)
            time.sleep(0.02)
        last = r.last_camera_update
        t0 = time.monotonic()
        while not any(t > last and not m for t, _s, m, _v in r.log) and time.monotonic() - t0 < 10:
            time.sleep(0.005)
        after = [(t, m) for t, _s, m, _v in r.log if t > last]
        assert after and not after[-1][1], r.log[-5:]  # the full-size frame came
        assert sum(m for _t, m in after) <= 1  # at most the moving frame in flight at the last message
        assert any(drawn[:-1]) and not drawn[-1]  # moving frames during the drag, then the full one
        assert r.stop.delay == pytest.approx(0.04, abs=0.02)  # follows the 20 ms messages
        assert tab.sent[-1][:2] == (48, 64)
        assert viewer._moving_cache[2].num_gaussians == 90  # moving frames drew the thinned scene
    finally:
        r.stopped.set()
        r.wake.set()
        r.join(5)


def test_full_frame_follows_the_stop_delay_after_a_moving_frame_of_the_last_view(viewer):
    """The last camera message of a drag arrives while the loop waits for the stop delay, so the loop
    draws a moving frame of that view; the full-size frame must follow once the stop delay has
    passed, not after ``stop_max_s`` (2 s here)."""
    cfg = RenderConfig(max_side=64, min_side=16, moving_gaussians=90, still_after_s=0.05, stop_max_s=2.0)
    r, tab, drawn = _render_loop(viewer, cfg)
    try:
        wxyz, pos, fov, _ = view_of_camera(_camera(), 0)
        tab.move(wxyz, pos, fov)
        t0 = time.monotonic()
        while not r.log and time.monotonic() - t0 < 10:  # the first view's full frame
            time.sleep(0.005)
        n = len(drawn)
        tab.move(wxyz, pos + np.array([0.01, 0.0, 0.0]), fov)  # the loop now waits for the stop delay
        time.sleep(0.01)
        tab.move(wxyz, pos + np.array([0.02, 0.0, 0.0]), fov)  # within it: a moving frame of this view
        last = r.last_camera_update
        while not any(t > last and not m for t, _s, m, _v in r.log) and time.monotonic() - last < 10:
            time.sleep(0.005)
        t_full = min(t for t, _s, m, _v in r.log if t > last and not m)
        assert drawn[n:] == [True, False]
        assert t_full - last < 1.0  # stop delay + two small frames, not stop_max_s
    finally:
        r.stopped.set()
        r.wake.set()
        r.join(5)
