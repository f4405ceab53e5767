"""StagePrep: the next stage's work started early in one worker thread, taken when the guess was right."""

from __future__ import annotations

import threading
import time

from realm.agent._prepare import StagePrep


def _work(log: list, key: str, seconds: float = 0.0, running: threading.Event | None = None):
    def fn():
        if running is not None:
            running.set()
        time.sleep(seconds)
        log.append((key, threading.current_thread().name))
        return f"views of {key}"

    return fn


def _local(key) -> bool:
    return key[0] == "local"


def test_a_right_guess_is_taken_from_the_worker_thread():
    log: list = []
    with StagePrep() as prep:
        prep.start(("local", 3), _work(log, "3", 0.05), supersedes=_local)
        prep.start(("local", 3), _work(log, "3 again"), supersedes=_local)  # started once per key
        t0 = time.perf_counter()
        out = prep.run(("local", 3), _work(log, "inline"))
        waited = time.perf_counter() - t0
    assert out == "views of 3" and [k for k, _ in log] == ["3"]
    assert log[0][1].startswith("realm-prepare") and waited < 0.05 + 0.5
    assert prep.hits == [("local", 3)] and prep.seconds["prep_used"] >= 0.05
    assert "prep_discarded" not in prep.seconds


def test_a_wrong_guess_is_discarded_and_the_stage_renders_its_own():
    log: list = []
    running = threading.Event()
    with StagePrep() as prep:
        prep.start(("local", 3), _work(log, "3", 0.1, running), supersedes=_local)
        assert running.wait(10)  # 3 runs (a running guess cannot be cancelled)
        prep.start(("local", 4), _work(log, "4"), supersedes=_local)  # queued behind it ...
        prep.start(("local", 5), _work(log, "5"), supersedes=_local)  # ... and superseded by this one
        out = prep.run(("local", 7), _work(log, "7"))
    assert out == "views of 7" and prep.hits == []
    # 4 never ran (cancelled while queued), 5 was cancelled when the stage asked for 7; 3 ran and is discarded
    assert [k for k, _ in log] == ["3", "7"] and all(t.startswith("realm-prepare") for _, t in log)
    assert prep.started == [("local", 3), ("local", 4), ("local", 5), ("local", 7)]
    assert prep.seconds["prep_discarded"] >= 0.1 and "prep_used" not in prep.seconds


def test_disabled_runs_inline_and_starts_nothing():
    log: list = []
    prep = StagePrep(enabled=False)
    prep.start(("local", 3), _work(log, "3"), supersedes=_local)
    assert prep.run(("local", 3), _work(log, "inline")) == "views of inline"
    prep.close()
    assert log == [("inline", threading.current_thread().name)] and prep.started == [] and not prep.seconds


def test_an_error_in_the_prepared_work_reaches_the_stage():
    def boom():
        raise ValueError("bad view")

    with StagePrep() as prep:
        prep.start(("local", 1), boom, supersedes=_local)
        try:
            prep.run(("local", 1), boom)
        except ValueError as e:
            assert "bad view" in str(e)
        else:
            raise AssertionError("the error was swallowed")


def test_a_taken_key_is_not_started_again():
    """A later round that guesses the same leader again (e.g. verification keeps it) renders nothing."""
    log: list = []
    with StagePrep() as prep:
        prep.start(("local", 3), _work(log, "3"), supersedes=_local)
        prep.run(("local", 3), _work(log, "inline"))
        prep.start(("local", 3), _work(log, "3 again"), supersedes=_local)
    assert [k for k, _ in log] == ["3"] and prep.started == [("local", 3)]
