"""Prompt files: every accepted form, and the errors."""

from __future__ import annotations

import json

import pytest

from realm.errors import ConfigError
from realm.eval import Query, default_prompts, parse_prompts, read_prompts


def test_all_accepted_forms():
    data = {
        "red mug": "the red mug",
        "apple": ["apple", "  green apple "],
        "kettle": {"implicit": "what boils water?", "explicit": ["the kettle"]},
        "plant": {"implicit": ["what needs watering?", "what is alive here?"]},
    }
    assert parse_prompts(data) == {
        "red mug": [Query("the red mug", "explicit")],
        "apple": [Query("apple"), Query("green apple")],
        "kettle": [Query("the kettle", "explicit"), Query("what boils water?", "implicit")],
        "plant": [Query("what needs watering?", "implicit"), Query("what is alive here?", "implicit")],
    }


def test_read_prompts_checks_object_names_and_fills_defaults(tmp_path):
    path = tmp_path / "object_dict.json"
    path.write_text(json.dumps({"mug": {"explicit": "the mug", "implicit": "what do I drink coffee from?"}}))
    got = read_prompts(path, ["mug", "spoon"])
    assert got == {
        "mug": [Query("the mug"), Query("what do I drink coffee from?", "implicit")],
        "spoon": [Query("spoon")],
    }
    assert list(read_prompts(path)) == ["mug"]
    with pytest.raises(ConfigError, match=r"object_dict.json: prompt for unknown object 'mug'"):
        read_prompts(path, ["spoon"])


@pytest.mark.parametrize(
    "data, match",
    [
        (["a", "b"], "expected a JSON object"),
        ({"mug": ""}, "object 'mug'"),
        ({"mug": []}, "object 'mug'"),
        ({"mug": 3}, "object 'mug'"),
        ({"mug": ["ok", 4]}, "object 'mug'"),
        ({"mug": {"explicit": "x", "vague": "y"}}, r"keys must be among"),
        ({"mug": {}}, r"keys must be among"),
    ],
)
def test_bad_prompt_data(tmp_path, data, match):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=match) as info:
        read_prompts(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_unreadable_prompt_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        read_prompts(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="bad.json: unreadable prompt file"):
        read_prompts(bad)


def test_query_validation_and_defaults():
    with pytest.raises(ConfigError):
        Query("x", "vague")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        Query("  ")
    assert default_prompts(["a", "b"]) == {"a": [Query("a")], "b": [Query("b")]}
