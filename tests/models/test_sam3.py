"""SAM 3 (sam3:DIR) on tiny random checkpoints loaded from disk: the tracker as box segmenter, the detector
as concept segmenter, both from one sam3_video folder (the released checkpoint's layout)."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from _tiny import TINY_SAM3_SIDE, one_torch_thread, random_image, save_tiny_sam3  # noqa: E402,F401

from realm.errors import ConfigError, ModelError, SceneFormatError  # noqa: E402
from realm.models import QueryAccounting, build_segmenter  # noqa: E402
from realm.models._concept import (  # noqa: E402
    ConceptInstance,
    ConceptMasks,
    ConceptSegmenter,
    answers_concepts,
    concept_id_map,
    segment_concept_many,
)
from realm.models._sam3 import Sam3ConceptSegmenter, Sam3Segmenter, Sam3TrackerSegmenter  # noqa: E402
from realm.models._sam_amg import SamAutomaticMaskGenerator  # noqa: E402
from realm.models._types import BoxSegmenter  # noqa: E402


@pytest.fixture(scope="module")
def video_dir(tmp_path_factory):
    return save_tiny_sam3(tmp_path_factory.mktemp("sam3_video"), kind="video")


@pytest.fixture(scope="module")
def tracker_dir(tmp_path_factory):
    return save_tiny_sam3(tmp_path_factory.mktemp("sam3_tracker"), kind="tracker")


@pytest.fixture(scope="module")
def detector_dir(tmp_path_factory):
    return save_tiny_sam3(tmp_path_factory.mktemp("sam3_detector"), kind="detector")


@pytest.fixture(scope="module")
def concept(detector_dir):
    return Sam3ConceptSegmenter(detector_dir, device="cpu", threshold=0.0)


# --------------------------------------------------------------------------- tracker (box prompts)


def test_tracker_segments_a_box_in_original_pixels(tracker_dir):
    seg = Sam3TrackerSegmenter(tracker_dir, device="cpu")
    assert isinstance(seg, BoxSegmenter) and seg.model_type == "sam3_tracker"
    assert seg.target_length == TINY_SAM3_SIDE and seg.pixel_mean == (0.5, 0.5, 0.5)
    tr = seg.transform_for((60, 90))
    assert not tr.preserve_aspect and tr.resized_hw == (TINY_SAM3_SIDE, TINY_SAM3_SIDE)  # stretched, as SAM 2
    img = random_image(60, 90)
    acc = QueryAccounting()
    with acc.activate():
        one = seg.segment(img, (10.0, 5.0, 60.0, 50.0), image_key="v0")
        two = seg.segment_boxes(img, [(10.0, 5.0, 60.0, 50.0), (0.0, 0.0, 30.0, 30.0)], image_key="v0")
    assert one.mask.shape == (60, 90) and one.mask.dtype == np.bool_ and np.isfinite(one.score)
    np.testing.assert_array_equal(one.mask, two[0].mask)  # batched = single, embedding cached
    assert acc.sam_calls == 3 and acc.mllm_calls == 0


def test_tracker_weights_come_from_a_video_checkpoint(video_dir):
    """The tracker of a sam3_video folder gets the saved tracker's weights, not a fresh random init."""
    from safetensors.torch import load_file

    seg = Sam3TrackerSegmenter(video_dir, device="cpu")
    assert seg.model_type == "sam3_video"
    saved = {}
    for f in video_dir.glob("*.safetensors"):
        saved.update(load_file(str(f)))
    own = seg.model.state_dict()
    key = "mask_decoder.iou_prediction_head.proj_out.weight"
    src = next(k for k in saved if k.endswith("tracker_model." + key))
    torch.testing.assert_close(own[key], saved[src])
    bb = "vision_encoder.backbone.embeddings.patch_embeddings.projection.weight"
    torch.testing.assert_close(own[bb], saved["detector_model." + bb])  # the shared backbone
    assert seg.segment(random_image(60, 90), (10, 10, 50, 40)).mask.shape == (60, 90)


def test_incomplete_tracker_weights_are_an_error(tmp_path, video_dir):
    from safetensors.torch import load_file, save_file

    bad = tmp_path / "bad"
    shutil.copytree(video_dir, bad)
    for f in bad.glob("*.safetensors"):
        state = {k: v for k, v in load_file(str(f)).items() if "iou_prediction_head" not in k}
        save_file(state, str(f), metadata={"format": "pt"})
    with pytest.raises(ModelError, match="tracker weights are incomplete"):
        Sam3TrackerSegmenter(bad, device="cpu")


def test_tracker_drives_automatic_masks(tracker_dir):
    seg = Sam3TrackerSegmenter(tracker_dir, device="cpu")
    amg = SamAutomaticMaskGenerator(seg, points_per_side=4, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    ids = amg.generate_id_map(random_image(60, 90, seed=2))
    assert ids.shape == (60, 90) and ids.dtype == np.int32 and ids.max() >= 1


# --------------------------------------------------------------------------- detector (concept prompts)


def test_concept_answer_shapes_order_and_accounting(concept):
    assert isinstance(concept, ConceptSegmenter) and answers_concepts(concept)
    img = random_image(60, 90)
    acc = QueryAccounting()
    with acc.activate():
        a = concept.segment_concept(img, "  The Red   Mug ")
    assert a.phrase == "the red mug" and a.error is None
    assert len(a.instances) == 8  # threshold 0: every one of the tiny detector's 8 queries
    scores = [i.score for i in a.instances]
    assert scores == sorted(scores, reverse=True) and all(0.0 < s < 1.0 for s in scores)
    for inst in a.instances:
        assert inst.mask.shape == (60, 90) and inst.mask.dtype == np.bool_
        x0, y0, x1, y1 = inst.box_xyxy
        assert 0 <= x0 <= x1 <= 90 and 0 <= y0 <= y1 <= 60
    assert acc.sam_calls == 1 and acc.mllm_calls == 0


def test_phrase_is_padded_to_the_processor_length(concept):
    enc = concept.encode_text("red mug", 3)
    assert enc["input_ids"].shape == (3, 32) and enc["attention_mask"].shape == (3, 32)
    n = int(enc["attention_mask"][0].sum())
    assert 3 <= n < 32 and int(enc["input_ids"][0, 0]) == concept.tokenizer.bos_token_id


def test_batch_equals_one_image_at_a_time(detector_dir):
    seg = Sam3ConceptSegmenter(detector_dir, device="cpu", threshold=0.0, batch_size=2)
    imgs = [random_image(60, 90, seed=s) for s in range(3)]
    batch = segment_concept_many(seg, imgs, "chair")
    assert len(batch) == 3
    for im, b in zip(imgs, batch, strict=True):
        one = seg.segment_concept(im, "chair")
        assert [round(i.score, 5) for i in one.instances] == [round(i.score, 5) for i in b.instances]
        np.testing.assert_array_equal(one.instances[0].mask, b.instances[0].mask)


def test_post_processing_scores_boxes_and_masks(concept):
    """Hand-made outputs: score = sigmoid(logit) * sigmoid(presence); boxes scaled from 0-1; masks upsampled."""
    logit = torch.tensor([[2.0, -3.0, 0.5]])
    presence = torch.tensor([[1.0]])
    boxes = torch.tensor([[[0.1, 0.2, 0.5, 1.0], [0.0, 0.0, 1.0, 1.0], [0.5, 0.5, 1.2, 0.9]]])
    masks = torch.full((1, 3, 4, 4), -10.0)
    masks[0, 0, :2, :2] = 10.0  # top-left quarter
    masks[0, 2, 2:, 2:] = 10.0  # bottom-right quarter
    out = SimpleNamespace(pred_logits=logit, presence_logits=presence, pred_boxes=boxes, pred_masks=masks)
    seg = Sam3ConceptSegmenter.__new__(Sam3ConceptSegmenter)
    seg.threshold, seg.mask_threshold, seg.name = 0.3, 0.5, "t"
    (a,) = seg.post_process(out, [(40, 80)], "mug")
    sig = torch.sigmoid
    assert [round(i.score, 6) for i in a.instances] == [
        round(float(sig(torch.tensor(2.0)) * sig(torch.tensor(1.0))), 6),
        round(float(sig(torch.tensor(0.5)) * sig(torch.tensor(1.0))), 6),
    ]  # the -3 query (0.035) is below 0.3
    assert a.instances[0].box_xyxy == pytest.approx((8.0, 8.0, 40.0, 40.0))
    assert a.instances[1].box_xyxy == pytest.approx((40.0, 20.0, 80.0, 36.0))  # clipped to the image
    m0, m1 = a.instances[0].mask, a.instances[1].mask
    # each quarter, its far corner rounded by the bilinear upsampling of the probabilities
    assert m0[:15, :30].all() and not m0[20:, :].any() and not m0[:, 40:].any() and 760 <= m0.sum() < 800
    assert m1[25:, 50:].all() and not m1[:20, :].any() and not m1[:, :40].any() and 760 <= m1.sum() < 800


def test_a_failed_pass_is_reported_not_raised(concept, monkeypatch):
    def boom(**kwargs):
        raise RuntimeError("CUDA out of memory\nmore")

    monkeypatch.setattr(concept, "model", boom)
    a = concept.segment_concept(random_image(), "mug")
    assert not a.found and a.error == "segmentation failed: RuntimeError: CUDA out of memory"


def test_concept_id_map_lets_the_confident_instance_win():
    m1 = np.zeros((4, 4), bool)
    m1[:, :3] = True
    m2 = np.zeros((4, 4), bool)
    m2[:, 2:] = True
    a = ConceptMasks("x", (ConceptInstance(m1, (0, 0, 3, 4), 0.4), ConceptInstance(m2, (2, 0, 4, 4), 0.9)))
    ids = concept_id_map([a], (4, 4))
    assert ids[:, 2:].tolist() == [[2, 2]] * 4 and ids[:, :2].tolist() == [[1, 1]] * 4
    assert concept_id_map([a], (4, 4), min_score=0.5)[:, :2].max() == 0
    with pytest.raises(ConfigError):
        concept_id_map([a], (5, 4))


# --------------------------------------------------------------------------- one spec, what the folder holds


def test_one_video_folder_does_both(video_dir):
    seg = build_segmenter(f"sam3:{video_dir}", device="cpu", threshold=0.0)
    assert isinstance(seg, Sam3Segmenter) and answers_concepts(seg) and seg.name.startswith("sam3:")
    img = random_image(60, 90)
    assert seg.segment(img, (5, 5, 40, 40)).mask.shape == (60, 90)
    assert len(seg.segment_concept(img, "table").instances) == 8


def test_folders_of_one_part_or_of_another_model(tmp_path, tracker_dir, detector_dir):
    trk = build_segmenter(f"sam3:{tracker_dir}", device="cpu")
    assert not answers_concepts(trk) and trk.segment(random_image(), (0, 0, 20, 20)).mask.any() in (
        True,
        False,
    )
    with pytest.raises(ModelError, match="has no detector"):
        trk.segment_concept(random_image(), "mug")
    det = build_segmenter(f"sam3:{detector_dir}", device="cpu")
    assert answers_concepts(det)
    with pytest.raises(ModelError, match="has no tracker"):
        det.segment(random_image(), (0, 0, 20, 20))
    other = tmp_path / "sam2"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "sam2"}))
    with pytest.raises(ModelError, match=r"model_type 'sam2' is not a SAM 3 model"):
        build_segmenter(f"sam3:{other}")
    with pytest.raises(ConfigError, match="'sam3:' needs a model directory"):
        build_segmenter("sam3:")


# --------------------------------------------------------------------------- mask source (realm field build --masks)


def test_mask_source_concept_and_automatic(tmp_path, video_dir):
    from realm._io import write_png
    from realm.field._sources import load_masks

    paths = []
    for k in range(2):
        p = tmp_path / f"v{k}.png"
        write_png(p, random_image(60, 90, seed=k))
        paths.append(p)

    class Cams(SimpleNamespace):
        def __len__(self):
            return len(self.names)

    cams = Cams(names=["v0.png", "v1.png"], image_paths=paths)
    concept = load_masks(f"sam3:{video_dir}#chair, red mug", tmp_path, cams, progress=False, device="cpu")
    assert concept.description == f"sam3:{video_dir.name}#chair, red mug" and not concept.associated
    assert [m.view for m in concept.masks] == ["v0.png", "v1.png"]
    for m in concept.masks:
        assert m.ids.shape == (60, 90) and m.ids.dtype == np.int32 and not m.associated
        ids = np.unique(m.ids[m.ids > 0])
        assert len(ids) >= 1 and ids.tolist() == list(range(1, len(ids) + 1))  # dense ids
    auto = load_masks(f"sam3:{video_dir}", tmp_path, cams, progress=False, device="cpu")
    assert auto.description == f"sam3:{video_dir.name}" and auto.masks[0].ids.shape == (60, 90)
    cams.image_paths = [paths[0], tmp_path / "missing.png"]
    with pytest.raises(SceneFormatError, match="training image missing"):
        load_masks(f"sam3:{video_dir}#chair", tmp_path, cams, progress=False, device="cpu")


def test_a_concept_segmenter_as_grounder(concept):
    from realm.models._concept import ConceptGrounder
    from realm.models._types import Grounder, MultiGrounder

    g = ConceptGrounder(concept, min_score=0.0)
    assert isinstance(g, Grounder) and isinstance(g, MultiGrounder) and g.name == f"concept:{concept.name}"
    img = random_image(60, 90, seed=4)
    acc = QueryAccounting()
    with acc.activate():
        m = g.ground_multi(img, "red mug")
        one = g.ground(img, "red mug")
    direct = concept.segment_concept(img, "red mug")
    assert [b.box_xyxy for b in m.boxes] == [i.box_xyxy for i in direct.instances]
    assert [b.score for b in m.boxes] == pytest.approx([i.score for i in direct.instances])
    assert one.found and one.box_xyxy == m.boxes[0].box_xyxy and one.extra["route"] == "concept"
    assert acc.mllm_calls == 0 and acc.sam_calls == 2  # one segmenter call per image asked, no MLLM call
    none = ConceptGrounder(concept, min_score=0.999).ground_multi(img, "red mug")
    assert none.absent and "no instance of 'red mug'" in none.explanation and not none.found
