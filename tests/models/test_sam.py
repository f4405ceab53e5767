"""SamBoxSegmenter end to end on tiny random SAM / SAM 2 checkpoints loaded from disk."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from _tiny import TINY_SAM_SIDE, one_torch_thread, save_tiny_sam, save_tiny_sam2  # noqa: E402,F401  (tests/models is on sys.path)

from realm.errors import ConfigError, ModelError  # noqa: E402
from realm.models import SamBoxSegmenter, SamSegmenterConfig  # noqa: E402
from realm.models._types import BoxMask, BoxSegmenter  # noqa: E402


@pytest.fixture(scope="module")
def sam_dir(tmp_path_factory):
    return save_tiny_sam(tmp_path_factory.mktemp("tiny_sam"))


@pytest.fixture(scope="module")
def sam2_dir(tmp_path_factory):
    return save_tiny_sam2(tmp_path_factory.mktemp("tiny_sam2"))


def _image(h=90, w=140, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


class EncoderSpy:
    """Counts forward calls of the vision encoder."""

    def __init__(self, seg: SamBoxSegmenter):
        self.calls = 0
        self._h = seg.model.vision_encoder.register_forward_hook(self._hook)

    def _hook(self, *_):
        self.calls += 1

    def close(self):
        self._h.remove()


@pytest.mark.parametrize("which", ["sam", "sam2"])
def test_segment_returns_mask_in_original_pixels(which, sam_dir, sam2_dir):
    seg = SamBoxSegmenter(sam_dir if which == "sam" else sam2_dir, device="cpu")
    assert isinstance(seg, BoxSegmenter)
    assert seg.model_type == which and seg.target_length == TINY_SAM_SIDE
    img = _image()
    out = seg.segment(img, (20.0, 10.0, 100.0, 70.0))
    assert isinstance(out, BoxMask)
    assert out.mask.shape == (90, 140) and out.mask.dtype == np.bool_
    assert np.isfinite(out.score) and out.latency_s > 0


def test_mask_is_thresholded_upscaled_logits(sam_dir):
    """The returned mask equals the decoder's logits mapped back by the frame transform, > threshold."""
    seg = SamBoxSegmenter(sam_dir, device="cpu")
    img = _image(64, 200)
    box = (30.0, 5.0, 150.0, 60.0)
    out = seg.segment(img, box)
    state = seg.image_state(img)
    low, iou = seg.decode(state, boxes_xyxy=np.array([box], np.float32), multimask=False)
    assert low.shape == (1, 1, TINY_SAM_SIDE // 4, TINY_SAM_SIDE // 4) and iou.shape == (1, 1)
    full = state.transform.logits_to_orig(low[0, 0])
    np.testing.assert_array_equal(out.mask, (full > 0).numpy())
    assert out.score == pytest.approx(float(iou[0, 0]))
    # the threshold is a real knob: -inf keeps everything, +inf nothing
    assert SamBoxSegmenter(sam_dir, device="cpu", mask_threshold=-1e9).segment(img, box).mask.all()
    assert not SamBoxSegmenter(sam_dir, device="cpu", mask_threshold=1e9).segment(img, box).mask.any()


def test_second_prompt_on_same_view_skips_the_image_encoder(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu", cache_size=2)
    spy = EncoderSpy(seg)
    a, b, c = _image(seed=1), _image(seed=2), _image(seed=3)
    seg.segment(a, (0, 0, 50, 50))
    assert spy.calls == 1
    seg.segment(a, (10, 10, 80, 60))  # same pixels (hash key): decoder only
    seg.segment(a.copy(), (5, 5, 30, 30))  # equal pixels, different buffer: still cached
    assert spy.calls == 1
    seg.segment(b, (0, 0, 50, 50))
    assert spy.calls == 2
    seg.segment(c, (0, 0, 50, 50))  # evicts a (LRU, size 2)
    seg.segment(b, (0, 0, 50, 50))
    assert spy.calls == 3
    seg.segment(a, (0, 0, 50, 50))
    assert spy.calls == 4
    spy.close()


def test_image_key_controls_the_cache(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu")
    spy = EncoderSpy(seg)
    img = _image(seed=4)
    seg.segment(img, (0, 0, 40, 40), image_key="view_007")
    seg.segment(img, (0, 0, 40, 40), image_key="view_007")
    assert spy.calls == 1
    seg.segment(img, (0, 0, 40, 40), image_key="view_008")  # a different key is a different view
    assert spy.calls == 2
    seg.clear_cache()
    seg.segment(img, (0, 0, 40, 40), image_key="view_007")
    assert spy.calls == 3
    spy.close()


def test_cached_result_equals_fresh_result(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu")
    img = _image(seed=5)
    first = seg.segment(img, (10, 20, 90, 80))
    again = seg.segment(img, (10, 20, 90, 80))
    fresh = SamBoxSegmenter(sam_dir, device="cpu").segment(img, (10, 20, 90, 80))
    np.testing.assert_array_equal(first.mask, again.mask)
    np.testing.assert_array_equal(first.mask, fresh.mask)
    assert first.score == pytest.approx(fresh.score)


def test_multimask_picks_highest_predicted_iou(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu", multimask=True)
    img = _image(seed=6)
    box = (15.0, 15.0, 120.0, 80.0)
    out = seg.segment(img, box)
    low, iou = seg.decode(seg.image_state(img), boxes_xyxy=np.array([box], np.float32), multimask=True)
    assert low.shape[:2] == (1, 3) and iou.shape == (1, 3)
    k = int(iou[0].argmax())
    assert out.score == pytest.approx(float(iou[0, k]))
    expect = seg.image_state(img).transform.logits_to_orig(low[0, k]) > 0
    np.testing.assert_array_equal(out.mask, expect.numpy())


def test_segment_boxes_batches_and_cleans_boxes(sam2_dir):
    seg = SamBoxSegmenter(sam2_dir, device="cpu")
    img = _image(seed=7)
    outs = seg.segment_boxes(img, [(0, 0, 40, 40), (100, 80, 10, 5), (-20, -5, 500, 500)])
    assert len(outs) == 3 and all(o.mask.shape == (90, 140) for o in outs)
    # corner order does not matter, out-of-image boxes are clipped
    swapped = seg.segment(img, (10, 5, 100, 80))
    np.testing.assert_array_equal(outs[1].mask, swapped.mask)
    full = seg.segment(img, (0, 0, 140, 90))
    np.testing.assert_array_equal(outs[2].mask, full.mask)
    assert seg.segment_boxes(img, np.zeros((0, 4))) == []
    with pytest.raises(ConfigError):
        seg.segment(img, (0, 0, float("nan"), 10))


def test_decode_points_batch_shapes(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu")
    state = seg.image_state(_image(seed=8))
    pts = torch.tensor([[[10.0, 10.0]], [[50.0, 40.0]], [[100.0, 70.0]]])
    low, iou = seg.decode(state, points_xy=pts, multimask=True)
    assert low.shape == (3, 3, TINY_SAM_SIDE // 4, TINY_SAM_SIDE // 4) and iou.shape == (3, 3)
    assert low.dtype == torch.float32
    with pytest.raises(ConfigError):
        seg.decode(state)


def test_from_config_and_bad_images(sam_dir):
    seg = SamBoxSegmenter.from_config(SamSegmenterConfig(model_dir=sam_dir, device="cpu", cache_size=1))
    assert seg.cache_size == 1 and seg.name.startswith("sam:")
    with pytest.raises(ConfigError):
        seg.segment(np.zeros((10, 10), np.uint8), (0, 0, 5, 5))
    with pytest.raises(ConfigError):
        seg.segment(np.zeros((10, 10, 3), np.float32), (0, 0, 5, 5))
    with pytest.raises(ConfigError):
        SamBoxSegmenter(sam_dir, device="cpu", cache_size=0)
    with pytest.raises(ConfigError):
        SamBoxSegmenter(sam_dir, device="cpu", dtype="float7")


def test_half_precision_weights_still_give_float_masks(sam_dir):
    seg = SamBoxSegmenter(sam_dir, device="cpu", dtype="bfloat16")
    assert next(seg.model.parameters()).dtype == torch.bfloat16
    out = seg.segment(_image(seed=9), (10, 10, 60, 60))
    assert out.mask.dtype == np.bool_ and np.isfinite(out.score)


def test_clear_model_errors(tmp_path, sam_dir):
    with pytest.raises(ModelError, match="does not exist"):
        SamBoxSegmenter(tmp_path / "nope", device="cpu")
    with pytest.raises(ModelError, match="config.json"):
        SamBoxSegmenter(tmp_path, device="cpu")
    other = tmp_path / "bert"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ModelError, match="not a SAM model"):
        SamBoxSegmenter(other, device="cpu")
    broken = tmp_path / "broken_sam"
    broken.mkdir()
    (broken / "config.json").write_text((sam_dir / "config.json").read_text())
    with pytest.raises(ModelError, match="could not load SamModel"):
        SamBoxSegmenter(broken, device="cpu")  # config but no weights
    with pytest.raises(ModelError, match="Hugging Face cache"):
        SamBoxSegmenter("no-such-org/no-such-sam-model", device="cpu")


def test_missing_transformers_is_a_model_error(sam_dir, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "transformers", None)  # makes `import transformers` fail
    with pytest.raises(ModelError, match="transformers is not installed"):
        SamBoxSegmenter(sam_dir, device="cpu")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_segment_matches_cpu(sam_dir):
    img = _image(seed=10)
    cpu = SamBoxSegmenter(sam_dir, device="cpu").segment(img, (10, 10, 100, 70))
    gpu = SamBoxSegmenter(sam_dir, device="cuda").segment(img, (10, 10, 100, 70))
    assert (cpu.mask == gpu.mask).mean() > 0.99
