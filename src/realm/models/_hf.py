"""Shared plumbing for local ``transformers`` models: find the model directory, read its config, pick a dtype.

Nothing here ever downloads: a model is a local directory, or a repo id already in the user's Hugging Face
cache (resolved with ``local_files_only=True``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from realm.errors import ConfigError, ModelError

_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "fp32": torch.float32,
    "float16": torch.float16,
    "fp16": torch.float16,
    "half": torch.float16,
    "bfloat16": torch.bfloat16,
    "bf16": torch.bfloat16,
}


def require_transformers() -> ModuleType:
    """Import ``transformers`` or raise a :class:`ModelError` saying how to get it."""
    try:
        import transformers
    except ImportError as e:
        raise ModelError(
            f"transformers is not installed ({e}); install the models extra: pip install 'realm-gs[models]'"
        ) from e
    return transformers


def resolve_model_dir(name_or_path: str | Path) -> Path:
    """A local model directory, or a repo id (``org/name``) already in the Hugging Face cache.

    Raises :class:`ModelError` when neither exists; never downloads.
    """
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        return path
    if path.exists():
        raise ModelError(f"{path}: is a file, expected a model directory (with config.json)")
    name = str(name_or_path)
    if name.count("/") == 1 and not name.startswith((".", "/", "~")):
        try:
            from huggingface_hub import snapshot_download

            return Path(snapshot_download(name, local_files_only=True))
        except Exception as e:  # LocalEntryNotFoundError, HFValidationError, ImportError, ...
            raise ModelError(
                f"{name}: no such local directory, and not in the Hugging Face cache ({type(e).__name__}); "
                "download the model yourself and pass its directory"
            ) from e
    raise ModelError(f"{path}: model directory does not exist")


def read_model_config(model_dir: Path) -> dict[str, Any]:
    """The parsed ``config.json`` of a model directory (ModelError if missing or malformed)."""
    if not (model_dir / "config.json").is_file():
        raise ModelError(f"{model_dir}: no config.json, not a transformers model directory")
    return read_optional_json(model_dir / "config.json")


def read_optional_json(path: Path) -> dict[str, Any]:
    """``path`` parsed as a JSON object, or ``{}`` if it does not exist (ModelError if malformed)."""
    if not path.is_file():
        return {}
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ModelError(f"{path}: unreadable JSON ({e})") from e
    if not isinstance(obj, dict):
        raise ModelError(f"{path}: expected a JSON object")
    return obj


def from_pretrained_kwargs(transformers_version: str, dtype: torch.dtype) -> dict[str, Any]:
    """``from_pretrained`` keywords: never download; ``dtype=`` on transformers >= 4.56, ``torch_dtype=`` before."""
    parts = [int(p) for p in transformers_version.split(".")[:2] if p.isdigit()]
    new = len(parts) == 2 and (parts[0] > 4 or (parts[0] == 4 and parts[1] >= 56))
    return {"local_files_only": True, ("dtype" if new else "torch_dtype"): dtype}


def load_local_model(
    name_or_path: str | Path, supported: Mapping[str, str], *, what: str, dtype: torch.dtype, **kwargs: Any
) -> tuple[Any, Path, str]:
    """Load a local checkpoint whose config ``model_type`` is a key of ``supported`` (value: the transformers
    class name). Returns (model on CPU, model directory, model_type); ModelError naming the directory if the
    directory, its config, its type or its weights are wrong. ``what`` names the expected kind in messages."""
    tf = require_transformers()
    model_dir = resolve_model_dir(name_or_path)
    model_type = read_model_config(model_dir).get("model_type")
    if not isinstance(model_type, str) or model_type not in supported:
        raise ModelError(
            f"{model_dir}: model_type {model_type!r} is not a {what} (supported: {', '.join(supported)})"
        )
    cls_name = supported[model_type]
    cls = getattr(tf, cls_name, None)
    if cls is None:
        raise ModelError(f"transformers {tf.__version__} has no {cls_name}; upgrade transformers")
    try:
        model = cls.from_pretrained(model_dir, **from_pretrained_kwargs(tf.__version__, dtype), **kwargs)
    except Exception as e:
        raise ModelError(f"{model_dir}: could not load {cls_name} ({type(e).__name__}: {e})") from e
    return model, model_dir, model_type


def load_local_tokenizer(model_dir: Path) -> Any:
    """The tokenizer saved in ``model_dir`` (never downloads; ModelError naming the directory if it can't load)."""
    tf = require_transformers()
    try:
        return tf.AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    except Exception as e:
        raise ModelError(f"{model_dir}: could not load the tokenizer ({type(e).__name__}: {e})") from e


def options_of(cfg: Any) -> dict[str, Any]:
    """The fields of the dataclass ``cfg`` as keywords, for a model whose config's fields are its constructor's
    parameters one for one (``cls(**options_of(cfg))``)."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def resolve_dtype(dtype: str | torch.dtype, device: torch.device) -> torch.dtype:
    """``"auto"`` -> float32 on CPU, bfloat16 on CUDA when supported else float16; names/torch dtypes pass."""
    if isinstance(dtype, torch.dtype):
        return dtype
    key = str(dtype).lower().removeprefix("torch.")
    if key == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    if key not in _DTYPES:
        raise ConfigError(f"dtype {dtype!r}: expected one of auto, {', '.join(sorted(set(_DTYPES)))}")
    return _DTYPES[key]
