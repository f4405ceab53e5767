"""Tiny randomly initialised models of the real architectures, saved to directories with
``save_pretrained`` so tests load them through exactly the code path users use.

Nothing here downloads anything; weights are random (seeded), so outputs are garbage but shapes, dtypes,
control flow, caching and post-processing are the real ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

TINY_SAM_SIDE = 256
"""Input side of the tiny SAM / SAM 2 (real checkpoints: 1024); the code reads it from the config."""

QWEN_SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
]
"""Qwen2.5-VL's special tokens; in the tiny tokenizer they get ids 0, 1, ... in this order."""

# A Qwen2-VL style chat template (system turn, image placeholder, generation prompt), written for the tests.
QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

_TOKENIZER_TEXT = [
    '{"found": true, "bbox_2d": [12, 34, 56, 78], "label": "red mug", "category": "mug"}',
    '```json\n[{"bbox_2d": [100, 200, 300, 400], "label": "the chair"}]\n```',
    "You are a helpful assistant. Locate the object the user describes and answer with JSON.",
    "system user assistant explanation not found none table lamp plant sofa window",
]


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models are dominated by thread start-up: on a busy 2-core machine one thread is ~100x faster.

    Import this fixture into a test module to apply it there (restored afterwards).
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


MASK_LOGIT_STD = 4.0
"""Spread the tiny SAMs' mask logits are rescaled to (random init gives ~1e-5, which makes every
threshold, stability score and mask trivially degenerate)."""
IOU_STD = 0.3
"""Spread of the tiny SAMs' IoU-head outputs (before SAM 2's sigmoid) after rescaling."""


@torch.no_grad()
def _calibrate_sam_heads(model, side: int, *, iou_bias: float) -> None:
    """Rescale the last layers of the mask decoder's hypernetwork MLPs and IoU head so logits and IoUs
    have realistic spreads (a deterministic function of the random weights)."""
    gen = torch.Generator().manual_seed(1234)
    pixels = torch.randn((1, 3, side, side), generator=gen)
    points = torch.rand((1, 8, 1, 2), generator=gen) * side
    iou_raw = []
    hook = model.mask_decoder.iou_prediction_head.proj_out.register_forward_hook(
        lambda _m, _i, out: iou_raw.append(out)
    )
    out = model(pixel_values=pixels, input_points=points, multimask_output=True)
    hook.remove()
    k_mask = MASK_LOGIT_STD / float(out.pred_masks.std())
    for mlp in model.mask_decoder.output_hypernetworks_mlps:
        mlp.proj_out.weight.mul_(k_mask)
        mlp.proj_out.bias.mul_(k_mask)
    head = model.mask_decoder.iou_prediction_head.proj_out
    head.weight.mul_(IOU_STD / float(iou_raw[0].std()))
    head.bias.fill_(iou_bias)


def _sam_prompt_and_decoder(side: int) -> dict:
    """Prompt encoder and mask decoder configs shared by the tiny SAM and SAM 2."""
    return dict(
        prompt_encoder_config=dict(hidden_size=32, image_size=side, patch_size=16, mask_input_channels=8),
        mask_decoder_config=dict(
            hidden_size=32, mlp_dim=64, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=32
        ),
    )


def save_tiny_sam(path: Path, *, seed: int = 0, side: int = TINY_SAM_SIDE) -> Path:
    """A tiny ``SamModel`` (ViT with 2 layers, hidden 32) saved to ``path``."""
    from transformers import SamConfig, SamModel

    torch.manual_seed(seed)
    cfg = SamConfig(
        vision_config=dict(
            hidden_size=32,
            output_channels=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=side,
            patch_size=16,
            window_size=4,
            global_attn_indexes=[1],
            num_pos_feats=16,
            mlp_dim=64,
        ),
        **_sam_prompt_and_decoder(side),
    )
    model = SamModel(cfg).eval()
    _calibrate_sam_heads(model, side, iou_bias=0.6)
    model.save_pretrained(path)
    return path


def save_tiny_sam2(path: Path, *, seed: int = 0, side: int = TINY_SAM_SIDE) -> Path:
    """A tiny ``Sam2Model`` (Hiera with 5 blocks, FPN hidden 32) saved to ``path``."""
    from transformers import Sam2Config, Sam2Model

    torch.manual_seed(seed)
    s4, s8, s16 = side // 4, side // 8, side // 16
    cfg = Sam2Config(
        vision_config=dict(
            backbone_config=dict(
                model_type="sam2_hiera_det_model",
                hidden_size=16,
                num_attention_heads=1,
                image_size=[side, side],
                blocks_per_stage=[1, 1, 2, 1],
                embed_dim_per_stage=[16, 32, 64, 128],
                num_attention_heads_per_stage=[1, 1, 1, 1],
                window_size_per_stage=[4, 4, 4, 4],
                global_attention_blocks=[3],
                window_positional_embedding_background_size=[4, 4],
            ),
            backbone_channel_list=[128, 64, 32, 16],
            backbone_feature_sizes=[[s4, s4], [s8, s8], [s16, s16]],
            fpn_hidden_size=32,
        ),
        **_sam_prompt_and_decoder(side),
    )
    model = Sam2Model(cfg).eval()
    _calibrate_sam_heads(model, side, iou_bias=0.0)
    model.save_pretrained(path)
    return path


def _train_bpe(texts: list[str], specials: list[str], vocab_size: int):
    """A byte-level BPE ``tokenizers.Tokenizer`` trained on ``texts`` (specials get ids 0, 1, ...)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts * 4, trainer)
    return tok


def save_tiny_qwen_tokenizer(path: Path, *, vocab_size: int = 400):
    """A byte-level BPE trained here on a few sentences, with Qwen's special tokens and a chat template."""
    from transformers import PreTrainedTokenizerFast

    tok = _train_bpe(_TOKENIZER_TEXT, QWEN_SPECIAL_TOKENS, vocab_size)
    hf = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=QWEN_SPECIAL_TOKENS[1:],
    )
    hf.chat_template = QWEN_CHAT_TEMPLATE
    hf.save_pretrained(path)
    return hf


def _qwen_text_config(tok, ids: dict[str, int], *, mrope_interleaved: bool | None = None, **extra) -> dict:
    """The tiny Qwen text decoder (1 layer, hidden 32, M-RoPE sections 2+3+3) of both Qwen VL generations."""
    rope = {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]}
    if mrope_interleaved is not None:
        rope["mrope_interleaved"] = mrope_interleaved
    return dict(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=4096,
        rope_parameters=rope,
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
        **extra,
    )


def _qwen_vision_token_ids(ids: dict[str, int]) -> dict[str, int]:
    """The image / video / vision start and end token ids a Qwen VL config names."""
    return dict(
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )


def _save_qwen(model, ids: dict[str, int], path: Path) -> None:
    """Save a tiny Qwen VL whose generation ends at <|im_end|> and pads with <|endoftext|>."""
    model.eval()
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(path)


def save_tiny_qwen25vl(path: Path, *, seed: int = 0, chat_template: bool = True) -> Path:
    """A tiny ``Qwen2_5_VLForConditionalGeneration`` (1 text layer, 1 vision block) + tokenizer + image
    processor config, saved to ``path`` the way a real checkpoint directory looks."""
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    path.mkdir(parents=True, exist_ok=True)
    tok = save_tiny_qwen_tokenizer(path)
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    torch.manual_seed(seed)
    cfg = Qwen2_5_VLConfig(
        text_config=_qwen_text_config(tok, ids),
        vision_config=dict(
            depth=1,
            hidden_size=16,
            intermediate_size=32,
            num_heads=2,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            window_size=112,
            out_hidden_size=32,
            fullatt_block_indexes=[0],
        ),
        **_qwen_vision_token_ids(ids),
    )
    _save_qwen(Qwen2_5_VLForConditionalGeneration(cfg), ids, path)
    # What a real checkpoint ships for the image processor (Qwen2.5-VL's values).
    prep = {
        "image_processor_type": "Qwen2VLImageProcessor",
        "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
        "min_pixels": 3136,
        "max_pixels": 12845056,
        "patch_size": 14,
        "temporal_patch_size": 2,
        "merge_size": 2,
    }
    (path / "preprocessor_config.json").write_text(json.dumps(prep, indent=2))
    if not chat_template:
        (path / "chat_template.jinja").unlink(missing_ok=True)
        tc = json.loads((path / "tokenizer_config.json").read_text())
        tc.pop("chat_template", None)
        (path / "tokenizer_config.json").write_text(json.dumps(tc, indent=2))
    return path


QWEN3_PREPROCESSOR = {
    "image_processor_type": "Qwen2VLImageProcessorFast",
    "image_mean": [0.5, 0.5, 0.5],
    "image_std": [0.5, 0.5, 0.5],
    "patch_size": 16,
    "temporal_patch_size": 2,
    "merge_size": 2,
    "size": {"longest_edge": 16777216, "shortest_edge": 65536},
}
"""What a Qwen3-VL checkpoint ships as preprocessor_config.json (Qwen3-VL-8B-Instruct's values)."""


def save_tiny_qwen3vl(path: Path, *, seed: int = 0, preprocessor: bool = True) -> Path:
    """A tiny ``Qwen3VLForConditionalGeneration`` (1 text layer, 2 vision blocks with one deepstack
    merger, patch 16) + tokenizer + image processor config, saved to ``path`` like a real checkpoint."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    path.mkdir(parents=True, exist_ok=True)
    tok = save_tiny_qwen_tokenizer(path)
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    torch.manual_seed(seed)
    cfg = Qwen3VLConfig(
        text_config=_qwen_text_config(tok, ids, head_dim=16, mrope_interleaved=True),
        vision_config=dict(
            depth=2,
            hidden_size=16,
            intermediate_size=32,
            num_heads=2,
            patch_size=16,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=32,
            num_position_embeddings=64,
            deepstack_visual_indexes=[0],
        ),
        **_qwen_vision_token_ids(ids),
    )
    _save_qwen(Qwen3VLForConditionalGeneration(cfg), ids, path)
    if preprocessor:
        (path / "preprocessor_config.json").write_text(json.dumps(QWEN3_PREPROCESSOR, indent=2))
    return path


def random_image(h: int = 60, w: int = 90, seed: int = 0):
    """(h, w, 3) uint8 noise, seeded."""
    import numpy as np

    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def force_reply(grounder, monkeypatch, reply: str) -> None:
    """Make a local Qwen grounder's generate() return the prompt followed by ``reply``'s tokens (the
    decoding and parsing under test)."""

    def fake_generate(input_ids, **kwargs):
        tail = grounder.tokenizer(reply, add_special_tokens=False, return_tensors="pt")["input_ids"]
        return torch.cat([input_ids, tail.to(input_ids.device)], dim=1)

    monkeypatch.setattr(grounder.model, "generate", fake_generate)


TINY_SAM3_SIDE = 112
"""Input side of the tiny SAM 3 (real checkpoints: 1008 = 72 patches of 14); the code reads it from the config."""

_SAM3_PHRASES = ["red mug", "chair", "all the chairs", "the blue lamp", "table", "plant", "sofa", "window"]


def save_tiny_clip_tokenizer(path: Path, *, vocab_size: int = 120):
    """A byte-level BPE trained here on a few noun phrases, with CLIP's start / end / pad tokens."""
    from tokenizers import processors
    from transformers import PreTrainedTokenizerFast

    tok = _train_bpe(_SAM3_PHRASES, ["<|endoftext|>", "<|startoftext|>"], vocab_size)
    bos, eos = tok.token_to_id("<|startoftext|>"), tok.token_to_id("<|endoftext|>")
    tok.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>",
        special_tokens=[("<|startoftext|>", bos), ("<|endoftext|>", eos)],
    )
    hf = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|startoftext|>",
        eos_token="<|endoftext|>",
        pad_token="<|endoftext|>",
    )
    hf.save_pretrained(path)
    return hf


def _sam3_vision(side: int) -> dict:
    """A 2-layer SAM 3 ViT (hidden 32, patch 14) with its FPN neck (hidden 32)."""
    g = side // 14
    vit = dict(
        model_type="sam3_vit_model",
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=side,
        patch_size=14,
        window_size=4,
        global_attn_indexes=[1],
        pretrain_image_size=side // 2,
    )
    return dict(
        backbone_config=vit, fpn_hidden_size=32, backbone_feature_sizes=[[4 * g] * 2, [2 * g] * 2, [g] * 2]
    )


def _sam3_detector_config(side: int, vocab_size: int, *, eos: int) -> dict:
    """The tiny SAM 3 detector: CLIP text encoder (1 layer), DETR encoder / decoder (1 layer, 8 queries)."""
    small = dict(hidden_size=32, num_attention_heads=2, intermediate_size=64)
    return dict(
        vision_config=_sam3_vision(side),
        text_config=dict(
            vocab_size=vocab_size,
            hidden_size=32,
            intermediate_size=64,
            projection_dim=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=32,
            bos_token_id=eos - 1 if eos > 0 else 0,
            eos_token_id=eos,
            pad_token_id=eos,
        ),
        geometry_encoder_config=dict(num_layers=1, **small),
        detr_encoder_config=dict(num_layers=1, **small),
        detr_decoder_config=dict(num_layers=1, num_queries=8, **small),
        mask_decoder_config=dict(hidden_size=32, num_upsampling_stages=3, num_attention_heads=2),
    )


def _sam3_tracker_config(side: int) -> dict:
    """The tiny SAM 3 tracker: SAM 2 style prompt encoder and mask decoder (hidden 32)."""
    cfg = _sam_prompt_and_decoder(side)
    cfg["prompt_encoder_config"]["patch_size"] = 14  # SAM 3's patch: the embedding grid is side / 14
    return dict(vision_config=_sam3_vision(side), image_size=side, **cfg)


SAM3_PRESENCE_LOGIT = 4.0
"""The tiny detector's presence logit (sigmoid 0.98): its instance scores are then about
sigmoid(query logit), so that some pass the real 0.3 threshold (random init gives 0.25 at best)."""


@torch.no_grad()
def _calibrate_sam3_presence(detector) -> None:
    """The presence head answers ~SAM3_PRESENCE_LOGIT for every image (as for a phrase that is there)."""
    head = detector.detr_decoder.presence_head.layer3
    head.weight.mul_(0.01)
    head.bias.fill_(SAM3_PRESENCE_LOGIT)


def save_tiny_sam3(path: Path, *, kind: str = "video", seed: int = 0, side: int = TINY_SAM3_SIDE) -> Path:
    """A tiny SAM 3 saved to ``path`` with its tokenizer: ``kind`` "video" (``Sam3VideoModel``: detector
    and tracker sharing one backbone, the layout of the released checkpoint), "detector" (``Sam3Model``)
    or "tracker" (``Sam3TrackerModel``)."""
    import transformers as tf

    path.mkdir(parents=True, exist_ok=True)
    tok = save_tiny_clip_tokenizer(path)
    torch.manual_seed(seed)
    det = _sam3_detector_config(side, len(tok), eos=tok.eos_token_id)
    if kind == "detector":
        model = tf.Sam3Model(tf.Sam3Config(**det)).eval()
        _calibrate_sam3_presence(model)
    elif kind == "tracker":
        model = tf.Sam3TrackerModel(tf.Sam3TrackerConfig(**_sam3_tracker_config(side))).eval()
        _calibrate_sam_heads(model, side, iou_bias=0.0)
    elif kind == "video":
        trk = dict(_sam3_tracker_config(side), memory_attention_hidden_size=32, memory_encoder_hidden_size=32)
        trk.update(memory_encoder_output_channels=16, mem_dim=16)
        model = tf.Sam3VideoModel(tf.Sam3VideoConfig(detector_config=det, tracker_config=trk)).eval()
        _calibrate_sam3_presence(model.detector_model)
    else:
        raise ValueError(kind)
    model.save_pretrained(path)
    prep = {"image_processor_type": "Sam3ImageProcessor", "image_mean": [0.5] * 3, "image_std": [0.5] * 3}
    (path / "preprocessor_config.json").write_text(json.dumps(prep))
    return path
