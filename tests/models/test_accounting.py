"""Per-query accounting of model calls (realm.models._accounting)."""

from __future__ import annotations

import asyncio
import threading
import time

from realm.models._accounting import (
    ModelCall,
    QueryAccounting,
    active_accounting,
    call_rounds,
    current_stage,
    record_call,
)


def call(a: float, b: float, kind: str = "mllm") -> ModelCall:
    return ModelCall(kind, "s", a, b)


def test_rounds_are_chains_of_overlapping_calls():
    # 0-1 and 0.5-2 overlap, 1.9-3 overlaps the second (a queued call issued while it ran): one round;
    # 3.5-4 starts after everything ended: a second round; 4-5 touches it: same round
    calls = [call(1.9, 3.0), call(0.0, 1.0), call(0.5, 2.0), call(3.5, 4.0), call(4.0, 5.0)]
    rounds = call_rounds(calls)
    assert [len(r) for r in rounds] == [3, 2]
    assert [c.issued_s for c in rounds[0]] == [0.0, 0.5, 1.9]
    assert call_rounds([]) == []
    assert len(call_rounds([call(0, 1), call(2, 3), call(4, 5)])) == 3


def test_recording_from_threads_is_complete_and_booked_to_stages():
    acc = QueryAccounting()
    assert active_accounting() is None
    record_call("mllm", issued=time.perf_counter())  # nothing active: dropped, no error

    def worker(i: int) -> None:
        for _ in range(50):
            acc.record("sam" if i % 2 else "mllm", issued=time.perf_counter(), image_wh=(28, 56))

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert acc.mllm_calls == 200 and acc.sam_calls == 200
    with acc.stage("local"):
        assert active_accounting() is acc and current_stage() == "local"
        record_call("mllm", issued=time.perf_counter(), prompt_tokens=10, completion_tokens=3)
        time.sleep(0.02)
    assert active_accounting() is None and current_stage() == ""
    s = acc.summary()
    assert s["stages"]["local"]["mllm_calls"] == 1 and s["stages"]["local"]["wall_s"] >= 0.02
    assert s["prompt_tokens"] == 10 and s["completion_tokens"] == 3
    assert s["image_pixels"] == 200 * 28 * 56 and s["images"] == 200


def test_context_follows_asyncio_tasks_and_to_thread():
    acc = QueryAccounting()

    async def one(delay: float) -> None:
        t0 = time.perf_counter()
        await asyncio.sleep(delay)
        record_call("mllm", issued=t0)
        await asyncio.to_thread(record_call, "sam", issued=time.perf_counter())

    async def stage_of_views() -> None:
        await asyncio.gather(*(one(0.01 * i) for i in range(1, 5)))

    with acc.stage("global"):
        asyncio.run(stage_of_views())
    with acc.stage("local"):
        asyncio.run(stage_of_views())
    s = acc.summary()
    assert s["mllm_calls"] == 8 and s["sam_calls"] == 8
    assert s["mllm_rounds"] == 2  # the local stage waited for the global one
    assert all(0.04 <= t < 1.0 for t in s["mllm_round_s"])  # each round lasts as long as its slowest call
    assert s["stages"]["global"]["mllm_calls"] == 4 and s["stages"]["local"]["sam_calls"] == 4
    assert s["prompt_tokens"] is None  # no server reported usage
