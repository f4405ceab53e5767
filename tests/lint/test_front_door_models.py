"""No simulated default anywhere a user can reach: the front door takes its models as required
arguments and says in one line what it accepts; the core never names the simulation plugin."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import realm
from realm.errors import ConfigError

CORE = ("models", "field", "agent", "render", "scene", "train", "edit", "eval")


def test_build_field_without_masks_names_the_choices(tmp_path: Path):
    with pytest.raises(ConfigError) as e:
        realm.build_field(tmp_path, out=tmp_path / "f")  # type: ignore[call-arg]
    msg = str(e.value)
    assert "\n" not in msg and "masks=" in msg and "sam:MODEL_DIR" in msg and "sim[" in msg, msg


def test_agent_without_models_names_the_choices(tmp_path: Path):
    with pytest.raises(ConfigError) as e:
        realm.Agent(tmp_path, tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and "grounder=" in msg and "segmenter=" in msg, msg
    assert "http(s)://" in msg and "qwen:DIR" in msg and "sam:DIR" in msg and "sim[" in msg, msg
    with pytest.raises(ConfigError, match="segmenter=") as e:
        realm.Agent(tmp_path, tmp_path, grounder="sim")
    assert "grounder=" not in str(e.value)


def test_the_core_never_names_the_simulation_plugin():
    src = Path(realm.__file__).parent
    pattern = re.compile(r"realm.sim|from realm import sim")
    hits = [
        f"{p.relative_to(src)}:{i}"
        for pkg in CORE
        for p in sorted((src / pkg).rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), start=1)
        if pattern.search(line)
    ]
    assert not hits, hits


def test_models_say_whether_they_are_simulated():
    from realm.models import build_segmenter, is_simulated, parse_spec
    from realm.models._sam import SamBoxSegmenter

    assert parse_spec("sim:seed=1").simulated and not parse_spec("sam:/m").simulated
    seg = build_segmenter("sim:seed=2")
    assert seg.simulated and is_simulated(seg) and not SamBoxSegmenter.simulated
    from realm.sim import LatencySegmenter

    assert LatencySegmenter(seg, 0.0).simulated  # wrappers forward the flag
