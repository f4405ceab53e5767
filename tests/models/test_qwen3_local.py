"""Qwen3VLGrounder end to end on a tiny random Qwen3-VL (+ a tokenizer trained here) loaded from disk."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from _tiny import (  # noqa: E402,F401
    force_reply,
    one_torch_thread,
    random_image,
    save_tiny_qwen3vl,
    save_tiny_qwen25vl,
)

from realm.errors import ConfigError, ModelError  # noqa: E402
from realm.models import build_grounder  # noqa: E402
from realm.models._frames import smart_resize  # noqa: E402
from realm.models._qwen3_local import QWEN3_PATCHER, Qwen3VLGrounder  # noqa: E402
from realm.models._qwen_local import QwenImagePatcher, QwenVLGrounder, _fallback_chat  # noqa: E402
from realm.models._types import Grounder, Grounding  # noqa: E402

MAX_NEW = 8


@pytest.fixture(scope="module")
def qwen3_dir(tmp_path_factory):
    return save_tiny_qwen3vl(tmp_path_factory.mktemp("tiny_qwen3"))


@pytest.fixture(scope="module")
def grounder(qwen3_dir):
    return Qwen3VLGrounder(qwen3_dir, device="cpu", max_new_tokens=MAX_NEW)


@pytest.mark.parametrize("hw", [(60, 90), (113, 57), (300, 410)])
def test_patcher_matches_the_image_processor_qwen3_vl_uses(hw):
    """Qwen3-VL's checkpoints name Qwen2VLImageProcessor with patch 16 and mean = std = 0.5."""
    transformers = pytest.importorskip("transformers")
    proc_cls = getattr(transformers, "Qwen2VLImageProcessorPil", None)
    if proc_cls is None:
        pytest.skip("this transformers has no torchvision-free Qwen2VLImageProcessorPil")
    patcher = QwenImagePatcher(
        patch_size=16, image_mean=(0.5,) * 3, image_std=(0.5,) * 3, max_pixels=32 * 32 * 64
    )
    img = random_image(*hw, seed=hw[0])
    ref = proc_cls(
        patch_size=16,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
        min_pixels=patcher.min_pixels,
        max_pixels=patcher.max_pixels,
    )(images=[img], return_tensors="pt")
    pv, grid, input_wh = patcher(img)
    torch.testing.assert_close(grid, ref["image_grid_thw"])
    assert pv.shape == ref["pixel_values"].shape and pv.shape[1] == 3 * 2 * 16 * 16
    torch.testing.assert_close(pv, ref["pixel_values"].float(), atol=1e-4, rtol=0)
    assert input_wh == (int(grid[0, 2]) * 16, int(grid[0, 1]) * 16)
    assert input_wh[0] % 32 == 0 and input_wh[1] % 32 == 0


def test_patcher_geometry_comes_from_the_checkpoint_or_qwen3_defaults(tmp_path, qwen3_dir):
    p = QwenImagePatcher.from_model_dir(qwen3_dir, defaults=QWEN3_PATCHER)
    assert (p.patch_size, p.merge_size, p.factor) == (16, 2, 32) and p.image_mean == (0.5, 0.5, 0.5)
    bare = save_tiny_qwen3vl(tmp_path / "bare", preprocessor=False)
    g = Qwen3VLGrounder(bare, device="cpu", max_new_tokens=2)
    assert g.patcher.factor == 32 and g.patcher.image_std == (0.5, 0.5, 0.5)  # Qwen3 defaults, not 2.5's
    assert (h := smart_resize(60, 90, factor=32)) == (64, 96) and g.patcher.input_wh((90, 60)) == h[::-1]


def test_frame_prompt_and_image_tokens(grounder):
    assert isinstance(grounder, Grounder) and isinstance(grounder, QwenVLGrounder)
    assert grounder.frame == "norm1000" and grounder.name.startswith("qwen3_vl-local:")
    text = grounder.build_prompt("the red mug", (96, 64))
    assert "0-1000" in text and "96 pixels wide" not in text  # a relative frame: no pixel size stated
    inputs, input_wh = grounder.encode(random_image(90, 130, seed=1), "the lamp")
    assert input_wh == (128, 96)  # smart_resize(90, 130, factor 32)
    ids = inputs["input_ids"][0]
    n_img = int((ids == grounder.image_token_id).sum())
    assert n_img == (128 // 32) * (96 // 32) == inputs["pixel_values"].shape[0] // 4
    where = torch.nonzero(ids == grounder.image_token_id).flatten()
    assert int(where[-1] - where[0]) + 1 == n_img
    assert int(ids[where[0] - 1]) == grounder.model.config.vision_start_token_id
    assert grounder._wants_mm_types and int(inputs["mm_token_type_ids"].sum()) == n_img


def test_checkpoint_template_renders_the_chatml_layout(grounder):
    assert grounder.chat_template_source == "chat_template.jinja"
    system = "SYS"
    rendered = grounder.tokenizer.apply_chat_template(
        [
            {"role": "system", "content": system},
            {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Q"}]},
        ],
        chat_template=grounder.chat_template,
        tokenize=False,
        add_generation_prompt=True,
    )
    assert rendered == _fallback_chat(system, "Q", grounder.image_token)


def test_random_model_runs_greedy_and_never_raises(grounder):
    g = grounder.ground(random_image(), "the red mug on the table")
    assert isinstance(g, Grounding) and g.raw_text and 1 <= g.extra["new_tokens"] <= MAX_NEW
    assert g.extra["input_wh"] == (96, 64) and g.extra["frame"] == "norm1000"
    assert grounder.generate_text(random_image(seed=3), "a chair") == grounder.generate_text(
        random_image(seed=3), "a chair"
    )


def test_reply_is_read_in_0_1000_and_mapped_to_original_pixels(grounder, monkeypatch):
    force_reply(
        grounder, monkeypatch, '{"found": true, "bbox_2d": [100, 250, 600, 1000], "label": "mug"}<|im_end|>'
    )
    g = grounder.ground(random_image(60, 90), "the mug")  # sent as 96 x 64; the frame does not depend on it
    assert g.found and g.error is None
    np.testing.assert_allclose(g.box_xyxy, [9.0, 15.0, 54.0, 60.0], atol=1e-6)
    force_reply(
        grounder,
        monkeypatch,
        '{"objects": [{"bbox_2d": [0, 0, 500, 500], "label": "a"}, {"bbox_2d": [500, 500, 1000, 1000], '
        '"label": "b"}], "explanation": "two"}<|im_end|>',
    )
    m = grounder.ground_multi(random_image(60, 90), "all the mugs")
    np.testing.assert_allclose(m.boxes[1].box_xyxy, [45.0, 30.0, 90.0, 60.0], atol=1e-6)


def test_spec_builds_it_and_wrong_folders_are_named(tmp_path, qwen3_dir):
    g = build_grounder(f"qwen3:{qwen3_dir}", device="cpu", max_new_tokens=2)
    assert isinstance(g, Qwen3VLGrounder) and g.frame == "norm1000"
    q25 = save_tiny_qwen25vl(tmp_path / "q25")
    with pytest.raises(ModelError, match=r"model_type 'qwen2_5_vl' is not a supported Qwen VL model"):
        build_grounder(f"qwen3:{q25}")
    with pytest.raises(ModelError, match=r"model_type 'qwen3_vl' is not a supported Qwen VL model"):
        build_grounder(f"qwen:{qwen3_dir}")
    with pytest.raises(ConfigError, match="needs a model directory"):
        build_grounder("qwen3:")
    with pytest.raises(ConfigError, match="norm1000 frame"):
        build_grounder(f"qwen3:{qwen3_dir}", frame="qwen2.5")
