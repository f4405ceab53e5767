"""QwenVLGrounder end to end on a tiny random Qwen2.5-VL (+ a tokenizer trained here) loaded from disk."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from _tiny import force_reply, one_torch_thread, random_image, save_tiny_qwen25vl  # noqa: E402,F401  (tests/models is on sys.path)

from realm.errors import ConfigError, ModelError  # noqa: E402
from realm.models._frames import smart_resize  # noqa: E402
from realm.models._qwen_local import QwenImagePatcher, QwenLocalConfig, QwenVLGrounder  # noqa: E402
from realm.models._types import Grounder, Grounding, ground_many  # noqa: E402

MAX_NEW = 12


@pytest.fixture(scope="module")
def qwen_dir(tmp_path_factory):
    return save_tiny_qwen25vl(tmp_path_factory.mktemp("tiny_qwen"))


@pytest.fixture(scope="module")
def grounder(qwen_dir):
    return QwenVLGrounder(qwen_dir, device="cpu", max_new_tokens=MAX_NEW)


# --------------------------------------------------------------------------- preprocessing


@pytest.mark.parametrize("hw", [(60, 90), (113, 57), (28, 28), (300, 410)])
def test_patcher_matches_transformers_qwen_image_processor(hw):
    transformers = pytest.importorskip("transformers")
    proc_cls = getattr(transformers, "Qwen2VLImageProcessorPil", None)
    if proc_cls is None:
        pytest.skip("this transformers has no torchvision-free Qwen2VLImageProcessorPil")
    patcher = QwenImagePatcher(max_pixels=28 * 28 * 64)
    img = random_image(*hw, seed=hw[0])
    ref = proc_cls(min_pixels=patcher.min_pixels, max_pixels=patcher.max_pixels)(
        images=[img], return_tensors="pt"
    )
    pv, grid, input_wh = patcher(img)
    torch.testing.assert_close(grid, ref["image_grid_thw"])
    assert pv.shape == ref["pixel_values"].shape and pv.dtype == torch.float32
    torch.testing.assert_close(pv, ref["pixel_values"].float(), atol=1e-4, rtol=0)
    assert input_wh == (int(grid[0, 2]) * 14, int(grid[0, 1]) * 14)


def test_patcher_sizes_follow_smart_resize():
    p = QwenImagePatcher(max_pixels=28 * 28 * 100)
    for w, h in [(90, 60), (1920, 1080), (30, 500)]:
        iw, ih = p.input_wh((w, h))
        assert (ih, iw) == smart_resize(h, w, max_pixels=28 * 28 * 100)
        assert iw % 28 == 0 and ih % 28 == 0 and iw * ih <= 28 * 28 * 100
    pv, grid, wh = p(random_image(60, 90))
    assert p.num_image_tokens(grid) == (wh[0] // 28) * (wh[1] // 28) == pv.shape[0] // 4
    with pytest.raises(ConfigError):
        p(np.zeros((10, 10), np.uint8))


def test_patcher_reads_the_checkpoint_config(qwen_dir):
    p = QwenImagePatcher.from_model_dir(qwen_dir, max_pixels=12345)
    assert (p.patch_size, p.merge_size, p.temporal_patch_size) == (14, 2, 2)
    assert p.max_pixels == 12345 and p.image_mean[0] == pytest.approx(0.48145466)


# --------------------------------------------------------------------------- grounder


def test_random_model_output_is_never_an_exception(grounder):
    assert isinstance(grounder, Grounder)
    assert grounder.frame == "qwen2.5" and grounder.chat_template_source == "chat_template.jinja"
    g = grounder.ground(random_image(), "the red mug on the table")
    assert isinstance(g, Grounding)
    assert g.found is False and g.box_xyxy is None and g.error  # garbage from a random model
    assert g.raw_text  # what the model wrote is kept
    assert 1 <= g.extra["new_tokens"] <= MAX_NEW
    assert g.extra["input_wh"] == (84, 56) and g.latency_s > 0


def test_generation_is_greedy_and_deterministic(grounder):
    a = grounder.generate_text(random_image(seed=3), "a chair")
    b = grounder.generate_text(random_image(seed=3), "a chair")
    assert a == b


def test_model_sees_expanded_image_tokens_and_3d_positions(grounder, monkeypatch):
    seen = {}
    inner = grounder.model.model
    orig = inner.get_rope_index

    def spy(*args, **kwargs):
        pos, deltas = orig(*args, **kwargs)
        seen.setdefault("pos", pos)
        seen.setdefault("grid", kwargs.get("image_grid_thw"))
        return pos, deltas

    monkeypatch.setattr(inner, "get_rope_index", spy)
    img = random_image(90, 130, seed=1)
    inputs, input_wh = grounder.encode(img, "the lamp")
    assert input_wh == (140, 84)  # smart_resize(90, 130) -> (84, 140)
    ids = inputs["input_ids"][0]
    n_img = int((ids == grounder.image_token_id).sum())
    assert n_img == (140 // 28) * (84 // 28) == inputs["pixel_values"].shape[0] // 4
    # the image tokens are one contiguous run between <|vision_start|> and <|vision_end|>
    where = torch.nonzero(ids == grounder.image_token_id).flatten()
    assert int(where[-1] - where[0]) + 1 == n_img
    assert int(ids[where[0] - 1]) == grounder.model.config.vision_start_token_id
    assert int(ids[where[-1] + 1]) == grounder.model.config.vision_end_token_id
    grounder.ground(img, "the lamp")
    if grounder._wants_mm_types:
        # image tokens get (t, h, w) rope positions spanning the 3 x 5 grid of merged patches
        pos = seen["pos"][:, 0, where]  # (3, n_img)
        assert pos[0].unique().numel() == 1
        assert pos[1].unique().numel() == 3 and pos[2].unique().numel() == 5
        torch.testing.assert_close(seen["grid"].cpu(), torch.tensor([[1, 6, 10]]))


def test_reply_is_parsed_in_the_qwen_frame_and_mapped_to_original_pixels(grounder, monkeypatch):
    reply = (
        '{"found": true, "bbox_2d": [21, 14, 63, 42], "label": "red mug", "category": "mug", '
        '"explanation": "it is red"}<|im_end|>{"bbox_2d": [0, 0, 1, 1]}'
    )
    force_reply(grounder, monkeypatch, reply)
    g = grounder.ground(random_image(60, 90), "the red mug")  # sent as 84 x 56
    assert g.found and g.error is None
    np.testing.assert_allclose(
        g.box_xyxy, [21 * 90 / 84, 14 * 60 / 56, 63 * 90 / 84, 42 * 60 / 56], atol=1e-6
    )
    assert (g.label, g.category) == ("red mug", "mug")
    assert g.raw_text.endswith('"it is red"}')  # cut at the stop token
    assert g.extra["frame"] == "qwen2.5" and g.extra["model"] == grounder.name


def test_qwen_box_tokens_survive_decoding(grounder, monkeypatch):
    reply = "<|object_ref_start|>the mug<|object_ref_end|><|box_start|>(21,14),(63,42)<|box_end|><|im_end|>"
    force_reply(grounder, monkeypatch, reply)
    g = grounder.ground(random_image(60, 90), "the mug")
    assert g.raw_text == reply.removesuffix("<|im_end|>")  # special tokens kept, stop token cut
    assert g.found and g.label == "the mug"
    np.testing.assert_allclose(
        g.box_xyxy, [21 * 90 / 84, 14 * 60 / 56, 63 * 90 / 84, 42 * 60 / 56], atol=1e-6
    )


def test_not_found_sentence_is_a_clean_not_found(grounder, monkeypatch):
    force_reply(grounder, monkeypatch, "There is no such object in the image.<|im_end|>")
    g = grounder.ground(random_image(), "a unicorn")
    assert not g.found and g.box_xyxy is None and g.raw_text == "There is no such object in the image."


def test_generation_failure_is_reported_not_raised(grounder, monkeypatch):
    def boom(**kwargs):
        raise RuntimeError("CUDA out of memory\nlots of detail")

    monkeypatch.setattr(grounder.model, "generate", boom)
    g = grounder.ground(random_image(), "the mug")
    assert not g.found and g.error == "generation failed: RuntimeError: CUDA out of memory"


def test_ground_many_in_threads(grounder):
    out = ground_many(grounder, [random_image(seed=s) for s in range(3)], "the mug", concurrency=2)
    assert len(out) == 3 and all(isinstance(g, Grounding) for g in out)


def test_checkpoint_without_chat_template_uses_chatml(tmp_path, grounder):
    d = save_tiny_qwen25vl(tmp_path / "no_template", chat_template=False)
    g2 = QwenVLGrounder.from_config(QwenLocalConfig(model_dir=d, device="cpu", max_new_tokens=4))
    assert g2.chat_template is None and g2.chat_template_source == "built-in"
    # the built-in ChatML layout renders exactly what the checkpoint's template renders
    assert g2.build_prompt("the mug", (84, 56)) == grounder.build_prompt("the mug", (84, 56))
    assert isinstance(g2.ground(random_image(), "the mug"), Grounding)


def test_clear_model_errors(tmp_path, qwen_dir):
    with pytest.raises(ModelError, match="does not exist"):
        QwenVLGrounder(tmp_path / "missing", device="cpu")
    sam_like = tmp_path / "sam"
    sam_like.mkdir()
    (sam_like / "config.json").write_text(json.dumps({"model_type": "sam"}))
    with pytest.raises(ModelError, match="not a supported Qwen VL model"):
        QwenVLGrounder(sam_like, device="cpu")
    no_tok = tmp_path / "no_tokenizer"
    no_tok.mkdir()
    shutil.copy(qwen_dir / "config.json", no_tok / "config.json")
    with pytest.raises(ModelError):
        QwenVLGrounder(no_tok, device="cpu")
    bad = tmp_path / "mismatched"
    shutil.copytree(qwen_dir, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["image_token_id"] = cfg["vision_start_token_id"]
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match="mismatched tokenizer"):
        QwenVLGrounder(bad, device="cpu")
    with pytest.raises(ConfigError):
        QwenVLGrounder(qwen_dir, device="cpu", max_new_tokens=0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_bf16_grounding_runs(qwen_dir):
    g = QwenVLGrounder(qwen_dir, device="cuda", dtype="auto", max_new_tokens=8)
    assert g.dtype in (torch.bfloat16, torch.float16)
    assert isinstance(g.ground(random_image(), "the mug"), Grounding)


# --------------------------------------------------------------------------- several targets


def test_ground_multi_uses_the_multi_prompt_and_reads_every_box(grounder, monkeypatch):
    text = grounder.build_prompt("all the mugs", (84, 56), multi=True)
    assert "EVERY object" in text and "all the mugs" in text
    assert "EVERY object" not in grounder.build_prompt("all the mugs", (84, 56))
    reply = (
        '{"objects": [{"bbox_2d": [21, 14, 63, 42], "label": "red mug", "category": "mug", "explanation": "red"},'
        ' {"bbox_2d": [0, 0, 28, 28], "label": "blue mug", "category": "mug", "explanation": "blue"}],'
        ' "explanation": "two mugs"}<|im_end|>'
    )
    force_reply(grounder, monkeypatch, reply)
    m = grounder.ground_multi(random_image(60, 90), "all the mugs")  # sent as 84 x 56
    assert m.error is None and [b.label for b in m.boxes] == ["red mug", "blue mug"]
    np.testing.assert_allclose(m.boxes[1].box_xyxy, [0, 0, 28 * 90 / 84, 28 * 60 / 56], atol=1e-6)
    assert m.extra["model"] == grounder.name and m.explanation == "two mugs"
    force_reply(grounder, monkeypatch, '{"objects": [], "explanation": "no knife"}<|im_end|>')
    m = grounder.ground_multi(random_image(), "the knife")
    assert m.absent and m.explanation == "no knife"


def test_ground_multi_generation_failure_is_reported(grounder, monkeypatch):
    def boom(**kwargs):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(grounder.model, "generate", boom)
    m = grounder.ground_multi(random_image(), "all the mugs")
    assert not m.boxes and not m.absent and m.error == "generation failed: RuntimeError: out of memory"
