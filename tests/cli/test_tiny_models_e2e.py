"""`realm field build --masks sam3:DIR` and `realm query --mllm qwen3:DIR --sam sam3:DIR` end to end on a tiny
synthetic scene, with tiny randomly initialised SAM 3 and Qwen3-VL checkpoints saved to disk (no weights can
be downloaded here: the models' answers are garbage, the code path is the one users run)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("transformers")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))
from _tiny import one_torch_thread, save_tiny_qwen3vl, save_tiny_sam3  # noqa: E402,F401

from realm.cli import main  # noqa: E402

FAST = [
    *("--cfg.n-cluster", "4", "--cfg.n-global", "2", "--cfg.fallback-views", "0", "--cfg.verify-margin", "0"),
    *("--cfg.render-max-side", "96", "--cfg.local-scale", "1", "--cfg.steps", "5", "--cfg.n-closeups", "1"),
    *("--cfg.max-local-views", "2", "--device", "cpu", "--backend", "torch"),
]
"""Query options that keep a CLI query with local transformers models short on the CPU."""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_models")
    return save_tiny_sam3(d / "sam3", kind="video"), save_tiny_qwen3vl(d / "qwen3")


def test_sam3_masks_build_a_field_and_qwen3_or_sam3_answer_queries(tiny_synth_world, tiny, tmp_path, capsys):
    _, scene, _ = tiny_synth_world
    sam3, qwen3 = tiny
    field = tmp_path / "field"
    build = ["field", "build", str(scene), "--masks", f"sam3:{sam3}#table,red mug", "--out", str(field)]
    assert main([*build, "--lift.max-side", "96", "--device", "cpu", "--backend", "torch"]) == 0
    said = capsys.readouterr().out
    assert "note: --masks sim" not in said and f"wrote {field}" in said and "from 32 views" in said
    doc = json.loads((field / "field.json").read_text())
    assert f"sam3:{sam3.name}#table,red mug" in json.dumps(doc)

    # an implicit sentence: the router sends it to the MLLM (the local Qwen3-VL), SAM 3's tracker boxes
    out = tmp_path / "q_mllm"
    q = ["query", str(scene), "what would I drink my coffee from?", "--field", str(field), "--out", str(out)]
    assert main([*q, "--mllm", f"qwen3:{qwen3}", "--sam", f"sam3:{sam3}", *FAST]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["route"] == "mllm" and r["models"]["grounder"].startswith("qwen3_vl-local:")
    assert r["models"]["segmenter"] == f"sam3:{sam3.name}" and r["models"]["simulated"] is False
    assert r["accounting"]["mllm_calls"] == len(r["global_answers"]) == 2
    assert all(a["raw_text"] for a in r["global_answers"])  # what the random Qwen3-VL wrote is kept

    # an explicit noun phrase: SAM 3's detector answers it in every view, no MLLM call
    out = tmp_path / "q_concept"
    q = ["query", str(scene), "the red mug", "--field", str(field), "--out", str(out)]
    assert main([*q, "--mllm", f"qwen3:{qwen3}", "--sam", f"sam3:{sam3}", *FAST]) == 0
    r = json.loads((out / "result.json").read_text())
    assert (
        r["route"] == "concept" and r["accounting"]["mllm_calls"] == 0 and r["accounting"]["mllm_rounds"] == 0
    )
    assert r["accounting"]["sam_calls"] >= 2 and len(r["global_answers"]) == 2
    assert "route: concept (an explicit noun phrase); 0 MLLM calls in 0 rounds" in capsys.readouterr().out
