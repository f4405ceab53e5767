"""Local Qwen3-VL grounder: the Qwen2.5-VL adapter's code path with Qwen3-VL's patch geometry and box frame.

What differs from Qwen2.5-VL (:mod:`realm.models._qwen_local`), read from transformers' Qwen3-VL
configuration and processor:

- vision patches are 16 pixels (merge 2), so the view is resized to sides that are multiples of 32 (the
  same :func:`~realm.models._frames.smart_resize` algorithm, factor 32) and normalised with mean = std =
  0.5 (``preprocessor_config.json`` overrides both when it has them);
- boxes come back in 0-1000 coordinates relative to the image (frame ``"norm1000"``), whatever the size
  the model saw: the prompt asks for that frame and the reply is mapped back with it;
- the chat template is the checkpoint's own (``chat_template.jinja`` / ``.json`` or the tokenizer's),
  rendered with a plain-string system turn, as for Qwen2.5-VL.

``qwen3_vl_moe`` checkpoints (Qwen3-VL-30B-A3B, 235B-A22B) load through the same class list.
"""

from __future__ import annotations

from typing import ClassVar

from realm.models._frames import BoxFrame
from realm.models._qwen_local import QwenImagePatcher, QwenVLGrounder

QWEN3_MODEL_CLASSES: dict[str, tuple[str, BoxFrame]] = {
    "qwen3_vl": ("Qwen3VLForConditionalGeneration", BoxFrame.NORM1000),
    "qwen3_vl_moe": ("Qwen3VLMoeForConditionalGeneration", BoxFrame.NORM1000),
}
"""config.json ``model_type`` -> (transformers class, box frame its grounding replies use)."""

QWEN3_PATCHER = QwenImagePatcher(
    patch_size=16, merge_size=2, temporal_patch_size=2, image_mean=(0.5, 0.5, 0.5), image_std=(0.5, 0.5, 0.5)
)
"""Qwen3-VL's image preprocessing where its preprocessor_config.json says nothing (transformers' defaults
for Qwen3-VL checkpoints: patch 16, merge 2, temporal 2, mean and std 0.5)."""


class Qwen3VLGrounder(QwenVLGrounder):
    """:class:`~realm.models.Grounder` running a local Qwen3-VL with greedy decoding (frame ``norm1000``).

    Same options, prompt, decoding and parsing as :class:`~realm.models.QwenVLGrounder`; a folder of any
    other model type is a :class:`~realm.errors.ModelError` naming it.
    """

    MODEL_CLASSES: ClassVar[dict[str, tuple[str, BoxFrame]]] = QWEN3_MODEL_CLASSES
    PATCHER_DEFAULTS: ClassVar[QwenImagePatcher] = QWEN3_PATCHER
