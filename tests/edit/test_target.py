"""Loading and checking target masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realm.edit import instance_mask, load_mask, resolve_target, validate_mask
from realm.errors import ConfigError, SceneFormatError


def test_load_mask_accepts_bool_and_01(tmp_path):
    m = np.zeros(10, bool)
    m[[1, 4]] = True
    np.save(tmp_path / "b.npy", m)
    np.save(tmp_path / "i.npy", m.astype(np.uint8))
    np.save(tmp_path / "f.npy", m.astype(np.float32))
    for name in ("b", "i", "f"):
        got = load_mask(tmp_path / f"{name}.npy", 10)
        assert got.dtype == torch.bool and torch.equal(got, torch.from_numpy(m))


@pytest.mark.parametrize(
    "array, words",
    [
        (np.zeros(9, bool), r"expected \(10,\)"),
        (np.zeros((10, 1), bool), r"expected \(10,\)"),
        (np.arange(10), "values other than 0/1"),
        (np.array(["a"] * 10), "dtype"),
    ],
)
def test_load_mask_rejects_bad_arrays(tmp_path, array, words):
    np.save(tmp_path / "m.npy", array)
    with pytest.raises(SceneFormatError, match=words) as e:
        load_mask(tmp_path / "m.npy", 10)
    assert str(tmp_path / "m.npy") in str(e.value)


def test_load_mask_missing_and_garbage(tmp_path):
    with pytest.raises(SceneFormatError, match="does not exist"):
        load_mask(tmp_path / "none.npy", 3)
    (tmp_path / "g.npy").write_bytes(b"not numpy")
    with pytest.raises(SceneFormatError, match="readable"):
        load_mask(tmp_path / "g.npy", 3)
    with pytest.raises(ConfigError):
        validate_mask(torch.ones(4), 3)


def test_resolve_target_modes(scene, tmp_path):
    n = len(scene)
    m = np.zeros(n, bool)
    m[:5] = True
    np.save(tmp_path / "mask3d.npy", m)
    t = resolve_target(tmp_path / "scene.ply", mask=tmp_path / "mask3d.npy", scene=scene)
    assert t.count == 5 and t.source["kind"] == "mask" and len(t.source["sha256"]) == 64
    with pytest.raises(ConfigError, match="exactly one"):
        resolve_target("x", scene=scene)
    with pytest.raises(ConfigError, match="exactly one"):
        resolve_target("x", mask=m, query="the mug", scene=scene)
    with pytest.raises(ConfigError, match="field"):
        resolve_target("x", query="the red box", scene=scene)


def test_instance_mask(scene):
    m = instance_mask(scene, 1)
    assert m.dtype == torch.bool and 0 < int(m.sum()) < len(scene)
    with pytest.raises(ConfigError):
        instance_mask(scene, 99)
    with pytest.raises(ConfigError):
        instance_mask(scene, 1, attribute="nope")


def test_resolve_target_query_mode_calls_the_agent(scene, monkeypatch):
    import realm.agent
    from realm.agent import QueryResult

    calls = {}
    n = len(scene)
    picked = {"mask": np.arange(n) < 7}

    class FakeAgent:
        def __init__(self, scene_path, field, **kw):
            calls.update(scene_path=scene_path, field=field, **kw)

        def query(self, sentence, **kw):
            calls["query"] = sentence
            return QueryResult(
                query=sentence, found=True, target_id=1, mask3d=picked["mask"], coarse_mask3d=picked["mask"]
            )

    monkeypatch.setattr(realm.agent, "Agent", FakeAgent)
    t = resolve_target("scene_dir", query="the red box", field="f.npz", mllm="sim", scene=scene)
    assert t.count == 7 and t.source == {
        "kind": "query",
        "query": "the red box",
        "field": "f.npz",
        "mllm": "sim",
    }
    assert calls == {
        "scene_path": "scene_dir",
        "query": "the red box",
        "field": "f.npz",
        "grounder": "sim",
        "segmenter": None,
    }
    t = resolve_target(
        "scene_dir", query="the red box", field="f.npz", mllm="http://h/v1", sam="sim", scene=scene
    )
    assert calls["grounder"] == "http://h/v1" and calls["segmenter"] == "sim" and t.source["sam"] == "sim"
    picked["mask"] = np.zeros(n, bool)
    with pytest.raises(ConfigError, match="not found"):
        resolve_target("scene_dir", query="the unicorn", field="f.npz", scene=scene)
