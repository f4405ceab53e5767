"""The accuracy suite's tracks: which scene tasks run, and the side-by-side table of the two tracks."""

from __future__ import annotations

from types import SimpleNamespace

from realm.bench import AccuracyConfig
from realm.bench._config import TableRow, split_track
from realm.bench._report import track_table


def test_suite_scenes_per_track() -> None:
    scenes = ("easy", "cluttered")
    assert AccuracyConfig(scenes=scenes).suite_scenes() == scenes
    assert AccuracyConfig(scenes=scenes, track="trained").suite_scenes() == (
        "easy@trained",
        "cluttered@trained",
    )
    both = AccuracyConfig(scenes=scenes, track="both").suite_scenes()
    assert both == ("easy", "cluttered", "easy@trained", "cluttered@trained")
    assert [split_track(s) for s in both[1:3]] == [("cluttered", "surfel"), ("easy", "trained")]


def _scene(miou: float) -> SimpleNamespace:
    return SimpleNamespace(miou=miou, mbiou=miou - 0.01, coarse_miou=miou - 0.1, right_object_rate=1.0)


def test_track_table_puts_the_tracks_side_by_side() -> None:
    per = {"easy": 0.9, "cluttered": 0.7, "easy@trained": 0.6, "cluttered@trained": 0.4}
    run = SimpleNamespace(scenes={k: _scene(v) for k, v in per.items()})
    row = TableRow("full method", "p0", "full", 0.0)
    res = SimpleNamespace(
        scenes=dict.fromkeys(per), runs={"p0": run}, plan=SimpleNamespace(main=(row,), ablations=())
    )
    lines = track_table(res)
    assert lines[0].startswith("| method | p | track | easy mIoU / mBIoU | cluttered mIoU / mBIoU |")
    surfel, trained = lines[2], lines[3]
    # each track's overall is the mean over its own scenes
    assert "| surfel | 90.0 / 89.0 | 70.0 / 69.0 | **80.0** | **79.0** |" in surfel
    assert "| trained | 60.0 / 59.0 | 40.0 / 39.0 | **50.0** | **49.0** |" in trained
    # one track: no track table (the main table as before)
    one = SimpleNamespace(**{**vars(res), "scenes": {"easy": None, "cluttered": None}})
    assert track_table(one) == []
