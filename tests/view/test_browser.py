"""``realm view`` in a real browser: headless Chromium (Debian's ``chromium`` package) driven by
Playwright's Python API, against a viewer serving a small synthetic scene.

The 2D models are SIMULATED (realm.sim, docs/SIMULATED_MODELS.md): evaluation tools reading the
scene's ground truth; at p = 0 the grounder names the queried object whenever it is visible. The
identity field is read from the ground-truth ids too (one-hot features), so the test trains nothing.
Screenshots go to ``$REALM_TEST_ARTIFACTS/view`` when that is set, else to the test's tmp folder.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch

CHROMIUM = os.environ.get("REALM_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1000, "height": 600}

pytest.importorskip("viser")
sync_api = pytest.importorskip("playwright.sync_api")
if shutil.which(CHROMIUM) is None and not Path(CHROMIUM).is_file():
    pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)", allow_module_level=True)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> Path:
    root = os.environ.get("REALM_TEST_ARTIFACTS")
    out = Path(root) / "view" if root else tmp_path_factory.mktemp("view_artifacts")
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from realm.sim import SynthConfig, generate_scene, write_scene
    from realm.view._query import ground_truth_field

    root = tmp_path_factory.mktemp("view")
    scene = root / "scene"
    cfg = SynthConfig.preset("small", seed=1, num_objects=4, num_train_views=8, num_test_views=1)
    write_scene(generate_scene(cfg), scene, device="cpu", render_backend="torch", progress=False)
    field = ground_truth_field(scene, root / "field")
    return root, scene, field


@pytest.fixture(scope="module")
def session(world):
    from realm.agent import QueryConfig
    from realm.view import RenderConfig, Viewer, ViewerConfig

    root, scene, field = world
    qcfg = QueryConfig(
        n_cluster=8, n_global=3, fallback_views=3, use_local=False, steps=5, render_max_side=128
    )
    v = Viewer(
        scene,
        field=field,
        mllm="sim:p=0",
        cfg=ViewerConfig(port=0, out=root / "out", render=RenderConfig(max_side=320)),
        query_cfg=qcfg,
        device="cpu",
        backend="torch",
    )
    v.warm_up()
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport=VIEWPORT)
        t_open = time.monotonic()
        page.goto(v.url)
        yield v, page, scene, t_open
        browser.close()
    v.close()


def _renderer(v, timeout: float = 60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if v.renderers:
            return next(iter(v.renderers.values()))
        time.sleep(0.05)
    raise AssertionError("no browser tab connected")


def _wait_still(r, *, after: float, version: int | None = None, timeout: float = 60.0) -> float:
    """Wait for a full-size frame sent after ``after`` (and of state ``version``); its send time."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for t, _side, moving, ver in reversed(r.log):
            if t > after and not moving and (version is None or ver >= version):
                time.sleep(0.4)  # let the browser decode and draw it
                return t
        time.sleep(0.02)
    raise AssertionError(f"no still frame within {timeout} s (log {r.log[-3:]})")


def _wait_view(r, v, *, after: float, timeout: float = 60.0) -> float:
    """Wait for a full-size frame of the current state drawn from the training view the answer moved
    the camera to (``Gui.focused``); its send time."""
    assert v.gui.focused is not None, "the answer moved no camera"
    centre = v.cameras.centers[v.gui.focused]
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        t = _wait_still(r, after=after, version=v.state.version, timeout=timeout)
        if np.allclose(r.last_frame.camera.centers[0], centre, atol=1e-3):
            return t
        after = t
    raise AssertionError(f"no frame from view {v.gui.focused} within {timeout} s")


def _wait_for(pred, timeout: float = 30.0) -> bool:
    t0 = time.monotonic()
    while not pred() and time.monotonic() - t0 < timeout:
        time.sleep(0.05)
    return bool(pred())


def _shot(page, path: Path) -> np.ndarray:
    from PIL import Image

    png = page.screenshot(path=str(path))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _gt_map(v, scene_dir: Path, frame, size: tuple[int, int]) -> np.ndarray:
    """Ground-truth instance id per screenshot pixel, for the camera the frame was drawn from."""
    from realm._io import resize_nearest
    from realm.render import render_id_map

    gt = torch.from_numpy(np.load(scene_dir / "gaussian_ids.npy").astype(np.int64))
    ids = render_id_map(v.scene, frame.camera, gt, background=0, backend="torch")[0].numpy()
    return resize_nearest(ids, width=size[0], height=size[1])


def _assert_overlaid(page, r, v, answered, gt, ids, left, plain_path) -> None:
    """The selection overlay of ``answered`` lies on the objects ``ids`` and covers them: compared with
    the same view once "clear selection" removed the selection (left of the panel only)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    t = r.log[-1][0]
    page.get_by_role("button", name="clear selection").click()
    assert _wait_for(lambda: not v.state.selection.any()), "clear selection did not clear it"
    _wait_still(r, after=t, version=v.state.version)
    plain = _shot(page, plain_path)
    changed = np.abs(answered - plain).sum(-1) > 60
    changed[:, left:] = False
    obj = np.isin(gt, ids)
    obj[:, left:] = False
    assert changed.sum() > 100
    near = binary_dilation(obj, iterations=4)
    assert changed[near].sum() / changed.sum() > 0.9, "overlay pixels outside the answer's objects"
    for i in ids:
        core = binary_erosion((gt == i) & obj, iterations=3)
        assert core.sum() > 20 and changed[core].mean() > 0.6, f"object {i} is not overlaid"


def _panel_left(page) -> int:
    box = page.get_by_role("button", name="ground").bounding_box()
    return int(box["x"]) - 24


def test_query_click_and_remove_preview_in_the_browser(session, artifacts):
    from scipy.ndimage import binary_dilation, binary_erosion, distance_transform_edt

    v, page, scene_dir, t_open = session
    r = _renderer(v)
    first_frame_s = _wait_still(r, after=0.0) - t_open
    page.wait_for_selector("canvas")
    for btn in page.locator(".mantine-Notification-closeButton").all():  # "software WebGL" notice
        btn.click()
    show_cams = page.get_by_role("checkbox").first
    assert not show_cams.is_checked() and not any(h.visible for h in v.gui.frustums), "frustums start shown"
    page.get_by_role("button", name="go to view").click()  # already there: the same frame stays
    time.sleep(0.5)
    before = _shot(page, artifacts / "01_first_frame.png")
    h, w = before.shape[:2]
    left = _panel_left(page)
    assert before[:, :left].std() > 10, "the canvas is blank"
    frame = r.last_frame
    gt = _gt_map(v, scene_dir, frame, (w, h))

    # still-frame latency after a camera stop (orbit drag with the mouse)
    page.mouse.move(200, 300)
    page.mouse.down()
    n_log = len(r.log)
    for k in range(80):  # a mouse at ~60 Hz, until the loop has drawn moving frames (a slow machine)
        page.mouse.move(200 + 2 * k, 300)
        time.sleep(0.016)
        if k >= 10 and any(m for _t, _s, m, _v in r.log[n_log:]):
            break
    page.mouse.up()
    time.sleep(2.0)  # then: the first full-size frame after the last camera update
    u = r.last_camera_update
    _wait_still(r, after=u)
    t_still = min(t for t, _s, moving, _v in r.log if t > u and not moving)
    latency = t_still - u
    assert latency < 5.0, (u, r.log[-8:])
    assert r.log[-1][1] == 320 and any(m for _t, _s, m, _v in r.log), r.log[-6:]
    page.get_by_role("button", name="go to view").click()
    t = _wait_still(r, after=t_still)

    # the query: the object the simulated grounder will name, as visible as possible left of the panel
    prompts = json.loads((scene_dir / "prompts.json").read_text())
    inst = {i["name"]: i["id"] for i in json.loads((scene_dir / "instances.json").read_text())}
    visible = {n: int((gt[:, :left] == inst[n]).sum()) for n in prompts}
    target = max(visible, key=visible.get)
    assert visible[target] > 200, visible
    page.locator("xpath=//*[text()='query']/following::input[1]").fill(prompts[target]["explicit"][0])
    t_click = time.perf_counter()
    page.get_by_role("button", name="ground").click()
    page.get_by_text("Votes per view").wait_for(timeout=120_000)
    round_trip = time.perf_counter() - t_click
    ans = v.gui.answer
    assert ans.found and ans.target_id == inst[target] and ans.label
    t = _wait_view(r, v, after=t)
    answered = _shot(page, artifacts / "02_answered.png")
    # the camera moved to the view that shows the answer best: it covers more of the frame than before
    gt_answered = _gt_map(v, scene_dir, r.last_frame, (w, h))
    share_before, share_after = (float((m == inst[target]).mean()) for m in (gt, gt_answered))
    assert share_after > share_before, (share_before, share_after)
    _assert_overlaid(page, r, v, answered, gt_answered, [inst[target]], left, artifacts / "02_plain.png")
    t = r.log[-1][0]

    # "targets: many": a query naming two objects selects both and the panel lists each one
    sets = json.loads((scene_dir / "queries.json").read_text())["queries"]
    sets = [q for q in sets if len(q["targets"]) == 2 and all(visible.get(n, 0) > 150 for n in q["targets"])]
    assert sets, "the scene has no two-object query"
    multi = max(sets, key=lambda q: min(visible[n] for n in q["targets"]))
    page.locator("xpath=//*[text()='targets']/following::input[1]").click()
    page.get_by_role("option", name="many").click()
    page.locator("xpath=//*[text()='query']/following::input[1]").fill(multi["text"])
    page.get_by_role("button", name="ground").click()
    page.get_by_text("Gaussians in all").wait_for(timeout=120_000)
    many_ans = v.gui.answer
    assert many_ans.mode == "many"
    assert {t.id for t in many_ans.targets} == {inst[n] for n in multi["targets"]}
    gtg = torch.from_numpy(np.load(scene_dir / "gaussian_ids.npy").astype(np.int64))
    union = torch.zeros_like(gtg, dtype=torch.bool)
    for n in multi["targets"]:
        union |= gtg == inst[n]
    assert (v.state.selection & union).sum() > 0.9 * union.sum() and not (v.state.selection & ~union).any()
    t = _wait_view(r, v, after=t)
    many = _shot(page, artifacts / "02b_answered_many.png")
    gt_many = _gt_map(v, scene_dir, r.last_frame, (w, h))
    _assert_overlaid(
        page, r, v, many, gt_many, [inst[n] for n in multi["targets"]], left, artifacts / "02c_plain.png"
    )
    t = r.log[-1][0]
    page.get_by_role("button", name="go to view").click()  # back to the first view
    t = _wait_still(r, after=t)
    assert np.allclose(r.last_frame.camera.world_to_cam, frame.camera.world_to_cam, atol=1e-4)

    # click another object: it alone is selected
    others = [n for n in prompts if n != target and visible[n] > 150]
    assert others, visible
    other = max(others, key=visible.get)
    m = gt == inst[other]
    m[:, left:] = False
    d = distance_transform_edt(m)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    page.mouse.click(float(x), float(y))
    t0 = time.monotonic()
    while v.state.selected_segments() != [inst[other]] and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    assert v.state.selected_segments() == [inst[other]]
    assert torch.equal(v.state.selection, gtg == inst[other])
    t = _wait_still(r, after=t, version=v.state.version)
    selected = _shot(page, artifacts / "03_selected.png")

    # removal preview: the object's pixels change, the rest of the picture does not
    page.get_by_role("button", name="remove").click()
    t0 = time.monotonic()
    while not v.state.edits and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    assert [e.op for e in v.state.edits] == ["remove"]
    _wait_still(r, after=t, version=v.state.version)
    removed = _shot(page, artifacts / "04_remove_preview.png")
    diff = np.abs(removed - selected).sum(-1)
    core = binary_erosion(m, iterations=3)
    far = ~binary_dilation(m, iterations=12)
    far[:, left:] = False
    assert (diff[core] > 60).mean() > 0.8, "the removed object's pixels did not change"
    assert np.median(diff[far]) < 20
    assert not list(Path(scene_dir).glob("edit*")), "the viewer wrote into the scene folder"
    print(
        f"\nviewer timings: first frame {first_frame_s:.1f} s after opening the page; still frame {latency:.2f} s after the camera stopped; query round trip "
        f"{round_trip:.2f} s (agent {ans.seconds:.2f} s); the answer's share of the frame {share_before:.2%} "
        f"before the query, {share_after:.2%} after it"
    )
    assert round_trip - ans.seconds < 2.0
