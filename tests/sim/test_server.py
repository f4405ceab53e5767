"""The latency-faithful OpenAI-compatible test server (realm.sim._server, an evaluation tool)."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from realm.models import OpenAIGrounder
from realm.models._accounting import QueryAccounting
from realm.models._frames import smart_resize
from realm.sim import SimGrounderConfig, SimView
from realm.sim._latency import LatencySegmenter
from realm.sim._models import SimulatedSegmenter
from realm.sim._server import (
    LatencyConfig,
    ServedSimGrounder,
    ServerConfig,
    encode_view,
    ground_truth_server,
)

MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"
INSTANCES = [
    {"id": 1, "name": "red mug", "category": "mug", "kind": "object"},
    {"id": 2, "name": "blue ball", "category": "ball", "kind": "object"},
]
PROMPTS = {
    "red mug": {"explicit": ["the red mug"], "implicit": ["what holds my coffee?"]},
    "blue ball": {"explicit": ["the blue ball"], "implicit": ["what do I throw to the dog?"]},
}
EXACT = SimGrounderConfig(jitter_frac=0.0, malformed_rate=0.0)


def make_view(seed: int, w: int = 200, h: int = 150) -> tuple[np.ndarray, np.ndarray, dict[int, tuple]]:
    """A textured render with two objects at seeded places; its id map; their GT boxes."""
    g = np.random.default_rng(seed)
    img = (g.random((h // 10 + 1, w // 10 + 1, 3)) * 120).astype(np.uint8).repeat(10, 0).repeat(10, 1)[:h, :w]
    img = np.ascontiguousarray(img)
    ids = np.zeros((h, w), np.int32)
    boxes = {}
    for iid, colour in ((1, (230, 30, 30)), (2, (30, 30, 230))):
        x0, y0 = int(g.integers(0, w - 60)), int(g.integers(0, h - 50))
        bw, bh = int(g.integers(20, 55)), int(g.integers(20, 45))
        ids[y0 : y0 + bh, x0 : x0 + bw] = iid
        img[y0 : y0 + bh, x0 : x0 + bw] = colour
        boxes[iid] = (x0, y0, x0 + bw, y0 + bh)
    return img, ids, boxes


def fast(**kw) -> ServerConfig:
    lat = {"latency_s": 0.02, "jitter": 0.0, "tail_rate": 0.0, "concurrency": 16, **kw.pop("latency", {})}
    return ServerConfig(model=MODEL, latency=LatencyConfig(**lat), **kw)


def test_answers_for_the_view_it_receives_with_usage_and_accounting():
    views = [make_view(s) for s in range(4)]
    with ground_truth_server(INSTANCES, PROMPTS, fast(), p=0.0, grounder_cfg=EXACT) as server:
        for k, (img, ids, _) in enumerate(views):
            server.registry.add(f"v{k}", img, ids)
        grounder = OpenAIGrounder(server.base_url, MODEL, max_pixels=28 * 28 * 24)
        grounder.check()
        acc = QueryAccounting()
        queries = ["the red mug", "what do I throw to the dog?"]
        with acc.stage("global"):
            out = [[grounder.ground(img, q) for q in queries] for img, _, _ in views]
    for (img, _, boxes), answers in zip(views, out, strict=True):
        h, w = img.shape[:2]
        sh, sw = smart_resize(h, w, max_pixels=28 * 28 * 24)
        tol = 0.5 * max(w / sw, h / sh) + 1e-6  # one rounding to integers of the sent image
        for iid, g in zip((1, 2), answers, strict=True):
            assert g.found and g.error is None, g
            assert np.allclose(g.box_xyxy, boxes[iid], atol=tol), (g.box_xyxy, boxes[iid], tol)
            assert g.extra["input_wh"] == [sw, sh]
            text_tokens = g.extra["usage"]["prompt_tokens"] - (sw // 28) * (sh // 28) - 2
            assert 100 < text_tokens < 1000, g.extra["usage"]
            assert g.extra["usage"]["completion_tokens"] > 5
    s = acc.summary()
    assert s["mllm_calls"] == 8 and s["mllm_rounds"] == 8  # one at a time: eight sequential rounds
    assert s["image_sizes"] == [f"{sw}x{sh}"] and s["image_pixels"] == 8 * sw * sh
    assert s["prompt_tokens"] == sum(g.extra["usage"]["prompt_tokens"] for a in out for g in a)
    assert s["stages"]["global"]["mllm_calls"] == 8 and s["stages"]["global"]["wall_s"] >= 8 * 0.02


def test_batch_slots_queue_requests_and_one_round_is_counted():
    img, ids, _ = make_view(0)
    cfg = fast(latency={"latency_s": 0.25, "concurrency": 2})
    with ground_truth_server(INSTANCES, PROMPTS, cfg, p=0.0, grounder_cfg=EXACT) as server:
        server.registry.add("v", img, ids)
        grounder = OpenAIGrounder(server.base_url, MODEL, concurrency=8)
        acc = QueryAccounting()

        async def many():
            with acc.activate():
                return await asyncio.gather(*(grounder.aground(img, "the red mug") for _ in range(6)))

        t0 = time.perf_counter()
        out = asyncio.run(many())
        wall = time.perf_counter() - t0
        stats = server.stats()
    assert all(g.found for g in out)
    assert stats.max_in_service == 2 and stats.max_waiting >= 3 and stats.requests == 6
    assert 3 * 0.25 <= wall < 3 * 0.25 + 1.0  # three waves of two
    assert acc.rounds == 1 and acc.mllm_calls == 6  # issued together: one sequential round


def test_latency_draws_are_seeded_with_a_slow_tail():
    cfg = LatencyConfig(latency_s=1.0, jitter=0.1, tail_rate=0.1, tail_factor=3.0, seed=3)
    t = np.array([cfg.service_time(f"req{i}") for i in range(4000)])
    slow = t > 2.0
    assert abs(slow.mean() - 0.1) < 0.02
    assert t[~slow].min() >= 0.9 and t[~slow].max() <= 1.1 and t[slow].min() >= 2.7
    assert cfg.service_time("req7") == t[7]
    assert LatencyConfig(seed=4).service_time("req7") != LatencyConfig(seed=3).service_time("req7")


def test_http_errors_like_vllm_and_the_server_survives():
    img, ids, _ = make_view(1)
    with ground_truth_server(INSTANCES, PROMPTS, fast(max_model_len=4096), p=0.0) as server:
        url = server.base_url
        with httpx.Client() as c:
            assert c.get(url + "/models").json()["data"][0]["id"] == MODEL
            assert c.post(url + "/chat/completions", content=b"{not json").status_code == 400
            part = {"type": "image_url", "image_url": {"url": "data:image/png;base64,AAAA"}}
            body = {"model": MODEL, "messages": [{"role": "user", "content": [part, part]}]}
            r = c.post(url + "/chat/completions", json=body)
            assert r.status_code == 400 and "At most 1 image" in r.json()["error"]["message"]
            r = c.post(url + "/chat/completions", json={**body, "model": "other"})
            assert r.status_code == 404
        # nothing registered: the view cannot be identified -> 422 -> a not-found answer with the reason
        g = OpenAIGrounder(url, MODEL, max_retries=0).ground(img, "the red mug")
        assert not g.found and "422" in g.error
        # a prompt longer than max_model_len -> 400 naming the limit
        g = OpenAIGrounder(url, MODEL, max_tokens=4000, max_retries=0).ground(img, "the red mug")
        assert not g.found and "maximum context length is 4096" in g.error
        server.registry.add("v", img, ids)
        assert OpenAIGrounder(url, MODEL).ground(img, "the red mug").found
        assert server.stats().errors == 5


def test_served_sim_grounder_registers_views_over_http_and_matches_the_in_process_one():
    from realm.sim import SimulatedGrounder

    sim = SimulatedGrounder(INSTANCES, PROMPTS, p=0.5, seed=2)
    views = [make_view(s, 320, 240) for s in range(5)]
    with ground_truth_server(INSTANCES, PROMPTS, fast(), p=0.5, seed=2) as server:
        served = ServedSimGrounder(OpenAIGrounder(server.base_url, MODEL), server.base_url)
        assert served.name.startswith("simulated")
        for k, (img, ids, _) in enumerate(views):
            view = SimView(f"view{k}", ids)
            a = served.ground(img, "what holds my coffee?", context=view)
            b = sim.ground(img, "what holds my coffee?", context=view)
            assert a.found == b.found
            if a.found:  # same seeded answer, through the model's frame and back
                assert np.allclose(a.box_xyxy, b.box_xyxy, atol=0.6), (a.box_xyxy, b.box_xyxy)
        assert len(server.registry) == 5
    # the wire format of a registration round-trips
    body = encode_view("k", views[0][0], views[0][1])
    assert body["width"] == 320 and body["height"] == 240


def test_latency_segmenter_waits_and_records_sam_calls():
    img, ids, boxes = make_view(0)
    seg = LatencySegmenter(SimulatedSegmenter(seed=0), 0.03)
    assert seg.name.startswith("simulated")
    acc = QueryAccounting()
    t0 = time.perf_counter()
    with acc.stage("local"):
        out = [seg.segment(img, boxes[1], image_key="v", context=SimView("v", ids)) for _ in range(3)]
    assert time.perf_counter() - t0 >= 3 * 0.03
    assert all(m.mask[ids == 1].mean() > 0.8 and m.latency_s >= 0.03 for m in out)
    s = acc.summary()
    assert s["sam_calls"] == 3 and s["stages"]["local"]["sam_calls"] == 3


def test_launcher_serves_from_a_scene_folder(tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "latency_server.py"
    spec = importlib.util.spec_from_file_location("_latency_server_launcher", script)
    launcher = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launcher)
    (tmp_path / "instances.json").write_text(json.dumps(INSTANCES))
    (tmp_path / "prompts.json").write_text(json.dumps(PROMPTS))
    args = launcher.parse_args([str(tmp_path), "--port", "0", "--latency", "0.01", "--model", MODEL])
    img, ids, boxes = make_view(5)
    with launcher.build_server(args) as server:
        assert server.base_url.startswith("http://127.0.0.1:")
        assert server.cfg.latency.concurrency == 16 and server.cfg.latency.tail_factor == 3.0
        served = ServedSimGrounder(OpenAIGrounder(server.base_url, MODEL), server.base_url)
        served.inner.check()
        g = served.ground(img, "the blue ball", context=SimView("v5", ids))
        assert g.error is None and g.extra["usage"]["prompt_tokens"] > 0
    assert launcher.main([str(tmp_path / "missing")]) == 1
    assert capsys.readouterr().err.startswith("latency_server: error:")


def test_a_call_dropped_by_a_round_deadline_is_recorded_as_cancelled():
    img, ids, _ = make_view(2)
    cfg = fast(latency={"latency_s": 0.05, "tail_rate": 1.0, "tail_factor": 40.0})  # every reply 2 s
    with ground_truth_server(INSTANCES, PROMPTS, cfg, p=0.0) as server:
        server.registry.add("v", img, ids)
        grounder = OpenAIGrounder(server.base_url, MODEL)
        acc = QueryAccounting()

        async def with_deadline():
            with acc.activate():
                task = asyncio.ensure_future(grounder.aground(img, "the red mug"))
                done, _ = await asyncio.wait([task], timeout=0.3)
                task.cancel()
                return done

        assert not asyncio.run(with_deadline())
    s = acc.summary()
    assert s["mllm_calls"] == 1 and s["mllm_cancelled"] == 1 and s["mllm_failed"] == 0
    assert 0.25 <= acc.calls[0].seconds < 1.5


def test_registry_tells_one_camera_at_two_resolutions_apart_by_size():
    from PIL import Image

    from realm.sim._server import HTTPFailure, ViewRegistry

    big, big_ids, _ = make_view(7, 640, 480)
    small = np.asarray(Image.fromarray(big).resize((320, 240), Image.Resampling.BILINEAR))
    small_ids = big_ids[::2, ::2]
    other, other_ids, _ = make_view(8, 640, 480)
    reg = ViewRegistry()
    reg.add("cam_small", small, small_ids)
    reg.add("cam_big", big, big_ids)
    reg.add("other", other, other_ids)
    sent_big = np.asarray(Image.fromarray(big).resize((644, 476), Image.Resampling.BICUBIC))
    sent_small = np.asarray(Image.fromarray(small).resize((308, 252), Image.Resampling.BICUBIC))
    assert reg.identify(sent_big).key == "cam_big"
    assert reg.identify(sent_small).key == "cam_small"
    assert reg.identify(other).key == "other"
    with pytest.raises(HTTPFailure, match="matches no registered view"):
        reg.identify(np.full_like(big, 255))
    assert reg.identify(sent_big).gt_ids.dtype == np.uint8  # ids kept in the smallest type


def test_the_answers_own_computation_is_inside_the_service_time():
    """A reply that takes the server 0.2 s to compute still comes after the 0.4 s service time, not
    0.6 s: the ground-truth lookup (an evaluation artifact) runs inside the batch slot's time."""
    img, ids, _ = make_view(3)
    with ground_truth_server(
        INSTANCES, PROMPTS, fast(latency={"latency_s": 0.4}), p=0.0, grounder_cfg=EXACT
    ) as server:
        server.registry.add("v", img, ids)
        inner = server.answerer

        def slow(image, text):
            time.sleep(0.2)
            return inner(image, text)

        server.answerer = slow
        grounder = OpenAIGrounder(server.base_url, MODEL)
        grounder.ground(img, "the red mug")  # connection set up
        t0 = time.perf_counter()
        g = grounder.ground(img, "the red mug")
        wall = time.perf_counter() - t0
    assert g.found and 0.4 <= wall < 0.55, wall
