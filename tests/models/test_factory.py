"""build_grounder: spec strings -> backends (no network needed here; discovery is in test_openai)."""

from __future__ import annotations

import pytest

from realm.errors import ConfigError, RealmError
from realm.models._factory import build_grounder
from realm.models._frames import BoxFrame
from realm.models._openai import OpenAIGrounder


def test_url_specs_build_openai_grounders():
    g = build_grounder("http://127.0.0.1:8000/v1#Qwen/Qwen2.5-VL-7B-Instruct", request_timeout_s=3.0)
    assert isinstance(g, OpenAIGrounder)
    assert g.model == "Qwen/Qwen2.5-VL-7B-Instruct" and g.frame is BoxFrame.QWEN25
    assert str(g.url) == "http://127.0.0.1:8000/v1/chat/completions" and g.config.request_timeout_s == 3.0
    g = build_grounder("https://api.example.com/v1", model="gpt-4o", api_key_env="MY_KEY", frame="norm1000")
    assert g.model == "gpt-4o" and g.frame is BoxFrame.NORM1000 and g.config.api_key_env == "MY_KEY"
    with pytest.raises(ConfigError, match="unexpected keyword argument 'bogus'"):
        build_grounder("http://127.0.0.1:8000/v1#m", bogus=1)


def test_qwen_spec_goes_to_the_local_backend(tmp_path):
    with pytest.raises(ConfigError, match="needs a model directory"):
        build_grounder("qwen:")
    with pytest.raises(ConfigError, match="qwen2.5 frame"):
        build_grounder(f"qwen:{tmp_path}", frame="gemini")
    with pytest.raises(RealmError, match=str(tmp_path / "nope")):
        build_grounder(f"qwen:{tmp_path / 'nope'}", device="cpu")


def test_sim_specs_go_to_the_simulation_factory():
    sim = pytest.importorskip("realm.sim")
    instances = [{"id": 1, "name": "red mug", "category": "mug", "kind": "object"}]
    prompts = {"red mug": {"explicit": ["the red mug"], "implicit": ["something to drink coffee from"]}}
    g = build_grounder("sim:p=0.25,seed=3", instances=instances, prompts=prompts)
    assert isinstance(g, sim.SimulatedGrounder) and g.p == 0.25 and g.seed == 3
    assert isinstance(build_grounder("sim", instances=instances, prompts=prompts), sim.SimulatedGrounder)
    with pytest.raises(ConfigError, match="needs a synthetic scene's ground truth"):
        build_grounder("sim:p=0.3")
    with pytest.raises(ConfigError, match="bogus"):
        build_grounder("sim:bogus=1", instances=instances, prompts=prompts)


@pytest.mark.parametrize("spec", ["", "gpt-4o", "ftp://host/v1", "qwen", "simulated", "openai:gpt-4o"])
def test_unknown_specs_name_the_spec(spec):
    with pytest.raises(ConfigError, match=f"unknown grounder spec {spec!r}"):
        build_grounder(spec)


def test_one_spec_parser_for_every_model():
    from realm.models import build_chat_client, build_segmenter, is_simulated, parse_spec

    assert (
        parse_spec("SIM:p=0.3,seed=1").kind == "sim"
        and parse_spec("SIM:p=0.3,seed=1").target == "p=0.3,seed=1"
    )
    assert parse_spec("HTTP://Host:8000/v1#Qwen/Model").fragment == "Qwen/Model"
    assert parse_spec("Sam:/Models/SAM").target == "/Models/SAM"  # the prefix folds case, the rest not
    assert parse_spec("/models/sam-vit-b").kind == "path" and parse_spec("builtin").kind == "builtin"
    assert is_simulated("sim") and is_simulated("Sim:seed=2") and not is_simulated("simulated")
    assert not is_simulated("http://127.0.0.1:1/v1")
    seg = build_segmenter("sim:seed=4,leak_rate=0")
    assert is_simulated(seg) and seg.seed == 4 and seg.cfg.leak_rate == 0
    with pytest.raises(ConfigError, match="unknown segmenter spec"):
        build_segmenter("http://127.0.0.1:1/v1")
    with pytest.raises(ConfigError, match="chat client spec"):
        build_chat_client("sim")
    assert build_chat_client("http://127.0.0.1:9/v1#tiny").model == "tiny"


def test_spec_prefixes_of_qwen3_sam3_and_the_simulated_concept_segmenter(tmp_path):
    from realm.models import build_segmenter, is_simulated, parse_spec

    assert parse_spec("Qwen3:/m/Qwen3-VL-8B").kind == "qwen3" and parse_spec("qwen3:/m/X").target == "/m/X"
    assert parse_spec("qwen:/m/X").kind == "qwen"  # 'qwen:' is not a prefix of 'qwen3:'
    assert parse_spec("SAM3:/m/sam3").kind == "sam3" and parse_spec("sam:/m/sam3").kind == "sam"
    assert parse_spec("sim-concept").kind == parse_spec("sim-concept:seed=2").kind == "sim-concept"
    assert parse_spec("sim-concept:seed=2").target == "seed=2"
    assert is_simulated("sim-concept") and is_simulated("Sim-Concept:miss_rate=0")
    assert not is_simulated("sam3:/m/sam3") and not is_simulated("sim-conceptual")
    with pytest.raises(ConfigError, match="qwen3:DIR"):
        build_grounder("qwen3")
    with pytest.raises(ConfigError, match="'sam3:' needs a model directory"):
        build_segmenter("sam3:")
    import realm.field  # noqa: F401  (registers the mask sources)
    from realm.models import model_choices

    assert "sam3:DIR" in model_choices("segmenter") and "sim-concept[:KEY=VALUE,...]" in model_choices(
        "segmenter"
    )
    assert "qwen3:DIR" in model_choices("grounder") and "sam3:MODEL_DIR[#PHRASE,...]" in model_choices(
        "masks"
    )
    with pytest.raises(RealmError, match=str(tmp_path / "nope")):
        build_segmenter(f"sam3:{tmp_path / 'nope'}")
