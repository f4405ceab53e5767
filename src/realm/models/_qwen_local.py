"""Local Qwen2.5-VL grounder: a transformers checkpoint on this machine, greedy decoding, shared parser.

The view is resized to :func:`~realm.models._frames.smart_resize` size FIRST (sides multiples of 28), so the
model's box frame (absolute pixels of its input, frame ``"qwen2.5"``) is known exactly; the reply is read
by :func:`~realm.models._parse.parse_grounding` and mapped back to original pixels.

transformers' Qwen processor cannot be loaded without torchvision (its video processor needs it), so the
image preprocessing is done here by :class:`QwenImagePatcher` (same algorithm as Qwen2-VL's image
processor, tested against it) and the prompt is rendered with the checkpoint's own chat template.
"""

from __future__ import annotations

import dataclasses
import inspect
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from PIL import Image

from realm._util import resolve_device
from realm.errors import ConfigError, ModelError
from realm.models._frames import QWEN_MAX_PIXELS, QWEN_MIN_PIXELS, BoxFrame, smart_resize
from realm.models._hf import (
    load_local_model,
    load_local_tokenizer,
    options_of,
    read_optional_json,
    resolve_dtype,
)
from realm.models._parse import parse_grounding, parse_multi_grounding
from realm.models._prompt import (
    grounding_system_prompt,
    grounding_user_prompt,
    multi_grounding_system_prompt,
    multi_grounding_user_prompt,
)
from realm.models._resize import check_rgb_image
from realm.models._types import Grounding, MultiGrounding, ViewContext

QWEN_MODEL_CLASSES: dict[str, tuple[str, BoxFrame]] = {
    "qwen2_5_vl": ("Qwen2_5_VLForConditionalGeneration", BoxFrame.QWEN25),
}
"""config.json ``model_type`` -> (transformers class, box frame its grounding replies use)."""

CLIP_MEAN: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
"""Qwen2(.5)-VL's default pixel mean (OpenAI CLIP), for images scaled to [0, 1]."""
CLIP_STD: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)
"""Qwen2(.5)-VL's default pixel std (OpenAI CLIP)."""

IMAGE_PAD = "<|image_pad|>"
"""Placeholder token the chat template writes once per image; expanded to one per merged patch."""


@dataclass(frozen=True)
class QwenImagePatcher:
    """Qwen2(.5)-VL image preprocessing: smart-resize, normalise, cut into flattened (temporal) patches.

    ``pixel_values`` rows are ordered merge-window by merge-window (the ``merge_size`` x ``merge_size``
    patches that become one LLM token are consecutive), each row ``C * temporal * patch * patch`` long; a
    still image is repeated ``temporal_patch_size`` times along time.
    """

    patch_size: int = 14
    """Vision patch side in pixels."""
    merge_size: int = 2
    """Patches merged (per side) into one LLM token."""
    temporal_patch_size: int = 2
    """Frames per temporal patch (a still image is repeated)."""
    min_pixels: int = QWEN_MIN_PIXELS
    """Lower pixel budget of the resized view."""
    max_pixels: int = QWEN_MAX_PIXELS
    """Upper pixel budget of the resized view (1280 LLM tokens by default)."""
    image_mean: tuple[float, float, float] = CLIP_MEAN
    """Per-channel mean for images scaled to [0, 1]."""
    image_std: tuple[float, float, float] = CLIP_STD
    """Per-channel std for images scaled to [0, 1]."""

    @classmethod
    def from_model_dir(
        cls,
        model_dir: Path,
        *,
        min_pixels: int = QWEN_MIN_PIXELS,
        max_pixels: int = QWEN_MAX_PIXELS,
        defaults: QwenImagePatcher | None = None,
    ) -> QwenImagePatcher:
        """Patch geometry and normalisation from ``preprocessor_config.json`` (``defaults``: what a key
        the file lacks takes, Qwen2.5-VL's when None); the pixel budget is ours (the view is resized
        before the model sees it, so the checkpoint's own budget never applies)."""
        prep = read_optional_json(model_dir / "preprocessor_config.json")
        d = defaults or cls()
        return cls(
            patch_size=int(prep.get("patch_size", d.patch_size)),
            merge_size=int(prep.get("merge_size", d.merge_size)),
            temporal_patch_size=int(prep.get("temporal_patch_size", d.temporal_patch_size)),
            min_pixels=int(min_pixels),
            max_pixels=int(max_pixels),
            image_mean=_rgb_triple(prep.get("image_mean", d.image_mean)),
            image_std=_rgb_triple(prep.get("image_std", d.image_std)),
        )

    @property
    def factor(self) -> int:
        """Resized sides are multiples of this (patch_size * merge_size = 28 for Qwen2.5-VL)."""
        return self.patch_size * self.merge_size

    def input_wh(self, orig_wh: tuple[int, int]) -> tuple[int, int]:
        """(width, height) the model sees for an original (width, height)."""
        h, w = smart_resize(
            int(orig_wh[1]),
            int(orig_wh[0]),
            factor=self.factor,
            min_pixels=self.min_pixels,
            max_pixels=self.max_pixels,
        )
        return w, h

    def resize(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (h, w, 3) uint8 at :meth:`input_wh` size (PIL bicubic, as Qwen's processor)."""
        h0, w0 = check_rgb_image(image)
        w, h = self.input_wh((w0, h0))
        if (h, w) == (h0, w0):
            return np.ascontiguousarray(image)
        return np.asarray(Image.fromarray(image).resize((w, h), Image.Resampling.BICUBIC))

    def __call__(self, image: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
        """(H, W, 3) uint8 -> (pixel_values (N, C*T*P*P) float32, image_grid_thw (1, 3) int64, input (w, h))."""
        resized = self.resize(image)
        h, w = resized.shape[:2]
        p, m, t = self.patch_size, self.merge_size, self.temporal_patch_size
        assert h % (p * m) == 0 and w % (p * m) == 0, (h, w, p, m)
        x: np.ndarray = resized.astype(np.float32) / 255.0
        x = (x - np.asarray(self.image_mean, np.float32)) / np.asarray(self.image_std, np.float32)
        x = x.transpose(2, 0, 1)  # (C, H, W)
        c = x.shape[0]
        gh, gw = h // p, w // p
        # (C, gh/m, m, p, gw/m, m, p) -> (gh/m, gw/m, m, m, C, p, p): merge windows outermost
        x = x.reshape(c, gh // m, m, p, gw // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)
        x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], t, p, p))  # repeat the frame in time
        pixel_values = torch.from_numpy(np.ascontiguousarray(x).reshape(gh * gw, c * t * p * p))
        grid_thw = torch.tensor([[1, gh, gw]], dtype=torch.int64)
        return pixel_values, grid_thw, (w, h)

    def num_image_tokens(self, grid_thw: torch.Tensor) -> int:
        """LLM tokens of one image: patches / merge_size**2."""
        return int(grid_thw.prod()) // (self.merge_size**2)


@dataclass(frozen=True)
class QwenLocalConfig:
    """Options of :class:`QwenVLGrounder` (exposed through tyro)."""

    model_dir: Path
    """Local Qwen2.5-VL transformers directory, or a repo id already in the HF cache."""
    device: str = "auto"
    """Torch device: "auto" (CUDA if available), "cpu", "cuda", "cuda:1", ..."""
    dtype: str = "auto"
    """Weights dtype: auto (bf16/fp16 on CUDA, fp32 on CPU), float32, float16 or bfloat16."""
    max_new_tokens: int = 256
    """Most tokens generated per answer (the JSON answer needs ~60)."""
    min_pixels: int = QWEN_MIN_PIXELS
    """Lower pixel budget of the view sent to the model."""
    max_pixels: int = QWEN_MAX_PIXELS
    """Upper pixel budget of the view sent to the model (visual tokens = pixels / 28**2)."""
    attn_implementation: str | None = None
    """transformers attention backend ("sdpa", "flash_attention_2", "eager"); None: transformers' default."""


class QwenVLGrounder:
    """:class:`~realm.models.Grounder` running a local Qwen2.5-VL with greedy decoding.

    ``ground(image, query)`` never raises for what the model writes (or fails to write): unusable
    answers are ``found=False`` with ``error`` set and ``raw_text`` kept.
    """

    MODEL_CLASSES: ClassVar[dict[str, tuple[str, BoxFrame]]] = QWEN_MODEL_CLASSES
    """config.json ``model_type`` -> (transformers class, box frame) this grounder loads."""
    PATCHER_DEFAULTS: ClassVar[QwenImagePatcher] = QwenImagePatcher()
    """Image preprocessing of a checkpoint whose preprocessor_config.json lacks a key."""
    simulated = False
    """A real model (it never reads ground truth)."""

    def __init__(
        self,
        model_dir: str | Path,
        *,
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "auto",
        max_new_tokens: int = 256,
        min_pixels: int = QWEN_MIN_PIXELS,
        max_pixels: int = QWEN_MAX_PIXELS,
        attn_implementation: str | None = None,
    ):
        if max_new_tokens < 1:
            raise ConfigError(f"max_new_tokens {max_new_tokens}: must be >= 1")
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.max_new_tokens = int(max_new_tokens)
        classes = {k: v[0] for k, v in self.MODEL_CLASSES.items()}
        kwargs = {} if attn_implementation is None else {"attn_implementation": attn_implementation}
        model, self.model_dir, model_type = load_local_model(
            model_dir, classes, what="supported Qwen VL model", dtype=self.dtype, **kwargs
        )
        self.frame = self.MODEL_CLASSES[model_type][1]
        self.patcher = QwenImagePatcher.from_model_dir(
            self.model_dir, min_pixels=min_pixels, max_pixels=max_pixels, defaults=self.PATCHER_DEFAULTS
        )
        self.tokenizer = load_local_tokenizer(self.model_dir)
        self.model = model.to(self.device).eval()
        self.name = f"{model_type}-local:{self.model_dir.name}"

        self.image_token_id = int(getattr(self.model.config, "image_token_id", -1))
        self.image_token = str(getattr(self.tokenizer, "image_token", None) or IMAGE_PAD)
        probe = self.tokenizer(self.image_token, add_special_tokens=False)["input_ids"]
        if probe != [self.image_token_id]:
            raise ModelError(
                f"{self.model_dir}: tokenizer encodes {self.image_token!r} as {probe}, but the model's "
                f"image_token_id is {self.image_token_id} (mismatched tokenizer)"
            )
        self.chat_template, self.chat_template_source = _find_chat_template(self.model_dir, self.tokenizer)
        # transformers >= 5 computes Qwen's 3D (time, height, width) rope positions from mm_token_type_ids.
        self._wants_mm_types = "mm_token_type_ids" in inspect.signature(self.model.forward).parameters
        self._stop_ids = _stop_token_ids(self.model, self.tokenizer)
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, cfg: QwenLocalConfig) -> QwenVLGrounder:
        return cls(**options_of(cfg))

    # ------------------------------------------------------------------ prompt
    def build_prompt(self, query: str, input_wh: tuple[int, int], *, multi: bool = False) -> str:
        """The full chat text (system + user turn with ONE image placeholder + generation prompt);
        ``multi``: the multi-target prompt (every matching object, or none)."""
        system = (multi_grounding_system_prompt if multi else grounding_system_prompt)(self.frame, input_wh)
        user = (multi_grounding_user_prompt if multi else grounding_user_prompt)(query)
        if self.chat_template is not None:
            messages = [
                {"role": "system", "content": system},  # a plain string: every Qwen template accepts it
                {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": user}]},
            ]
            text = self.tokenizer.apply_chat_template(
                messages, chat_template=self.chat_template, tokenize=False, add_generation_prompt=True
            )
            if isinstance(text, str) and text.count(self.image_token) == 1:
                return text
        return _fallback_chat(system, user, self.image_token)

    def encode(
        self, image: np.ndarray, query: str, *, multi: bool = False
    ) -> tuple[dict[str, torch.Tensor], tuple[int, int]]:
        """Model inputs for one view and query, and the (width, height) the model sees."""
        pixel_values, grid_thw, input_wh = self.patcher(image)
        text = self.build_prompt(query, input_wh, multi=multi)
        n = self.patcher.num_image_tokens(grid_thw)
        text = text.replace(self.image_token, self.image_token * n, 1)
        enc = self.tokenizer(text, return_tensors="pt", add_special_tokens=False)
        ids = enc["input_ids"]
        assert int((ids == self.image_token_id).sum()) == n, (int((ids == self.image_token_id).sum()), n)
        inputs = {
            "input_ids": ids.to(self.device),
            "attention_mask": enc["attention_mask"].to(self.device),
            "pixel_values": pixel_values.to(self.device, self.dtype),
            "image_grid_thw": grid_thw.to(self.device),
        }
        if self._wants_mm_types:
            inputs["mm_token_type_ids"] = (ids == self.image_token_id).to(torch.int32).to(self.device)
        return inputs, input_wh

    # ------------------------------------------------------------------ public
    def generate_text(
        self, image: np.ndarray, query: str, *, multi: bool = False
    ) -> tuple[str, tuple[int, int], int]:
        """Greedy reply text (special end tokens removed), the input (w, h) and the number of new tokens."""
        inputs, input_wh = self.encode(image, query, multi=multi)
        pad = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self._stop_ids[0]
        with self._lock, torch.inference_mode():
            out = self.model.generate(
                **inputs,
                max_new_tokens=self.max_new_tokens,
                do_sample=False,
                num_beams=1,
                eos_token_id=self._stop_ids,
                pad_token_id=pad,
            )
        new = out[0, inputs["input_ids"].shape[1] :].tolist()
        stops = [i for i, t in enumerate(new) if t in self._stop_ids]
        kept = new[: stops[0]] if stops else new
        # Keep special tokens other than the stop tokens: Qwen's <|box_start|>..<|box_end|> carry boxes.
        text = self.tokenizer.decode(kept, skip_special_tokens=False, clean_up_tokenization_spaces=False)
        return text.strip(), input_wh, len(new)

    def ground(self, image: np.ndarray, query: str, *, context: ViewContext | None = None) -> Grounding:
        """Box ``query`` in ``image`` (H, W, 3) uint8. Never raises for bad model output. ``context``
        (ground truth, for simulated models) is ignored."""
        return self._answer(image, query, multi=False)

    def ground_multi(
        self, image: np.ndarray, query: str, *, context: ViewContext | None = None
    ) -> MultiGrounding:
        """Box EVERY object ``query`` means (zero, one or several) with the multi-target prompt; never
        raises for bad model output. ``context`` is ignored."""
        return self._answer(image, query, multi=True)

    def _answer(self, image: np.ndarray, query: str, *, multi: bool):
        h, w = check_rgb_image(image)
        t0 = time.perf_counter()
        input_wh = self.patcher.input_wh((w, h))
        try:
            text, input_wh, n_new = self.generate_text(image, query, multi=multi)
        except Exception as e:  # generation failures (OOM, ...) are reported like a server error
            error = f"generation failed: {type(e).__name__}: {e}".splitlines()[0]
            extra: dict[str, Any] = {"model": self.name, "input_wh": input_wh}
            if multi:
                return MultiGrounding((), error=error, latency_s=time.perf_counter() - t0, extra=extra)
            return Grounding(
                found=False, box_xyxy=None, error=error, latency_s=time.perf_counter() - t0, extra=extra
            )
        parse = parse_multi_grounding if multi else parse_grounding
        g = parse(text, frame=self.frame, orig_wh=(w, h), input_wh=input_wh)
        extra = {
            **g.extra,
            "model": self.name,
            "input_wh": input_wh,
            "new_tokens": n_new,
            "chat_template": self.chat_template_source,
        }
        return dataclasses.replace(g, raw_text=text, latency_s=time.perf_counter() - t0, extra=extra)


def _find_chat_template(model_dir: Path, tokenizer) -> tuple[str | None, str]:
    """The checkpoint's chat template and where it came from: the processor's (chat_template.jinja /
    chat_template.json), else the tokenizer's, else (None, "built-in")."""
    jinja = model_dir / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text(), jinja.name
    tmpl = read_optional_json(model_dir / "chat_template.json").get("chat_template")
    if isinstance(tmpl, str) and tmpl:
        return tmpl, "chat_template.json"
    tmpl = getattr(tokenizer, "chat_template", None)
    if isinstance(tmpl, str) and tmpl:
        return tmpl, "tokenizer_config.json"
    return None, "built-in"


def _fallback_chat(system: str, user: str, image_token: str) -> str:
    """Qwen's ChatML layout, for checkpoints without a usable chat template."""
    return (
        f"<|im_start|>system\n{system}<|im_end|>\n"
        f"<|im_start|>user\n<|vision_start|>{image_token}<|vision_end|>{user}<|im_end|>\n"
        f"<|im_start|>assistant\n"
    )


def _stop_token_ids(model, tokenizer) -> list[int]:
    """Token ids that end an answer: the generation config's eos id(s), <|im_end|> and <|endoftext|>."""
    ids: list[int] = []
    eos = getattr(model.generation_config, "eos_token_id", None)
    for v in eos if isinstance(eos, list | tuple) else [eos]:
        if isinstance(v, int):
            ids.append(v)
    for tok in ("<|im_end|>", "<|endoftext|>"):
        tid = tokenizer.convert_tokens_to_ids(tok)
        if isinstance(tid, int) and tid != getattr(tokenizer, "unk_token_id", None) and tid not in ids:
            ids.append(tid)
    if tokenizer.eos_token_id is not None and tokenizer.eos_token_id not in ids:
        ids.append(int(tokenizer.eos_token_id))
    if not ids:
        raise ModelError("tokenizer and generation config define no end-of-answer token")
    return ids


def _rgb_triple(values: Any) -> tuple[float, float, float]:
    """Three floats (a processor config's per-channel mean or std)."""
    r, g, b = (float(v) for v in values)
    return r, g, b
