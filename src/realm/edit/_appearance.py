"""Appearance edits of the target that need no rendering: colour transfer from a reference image and
text recolouring ("make it gold", "paint it matte blue"). Only the target's SH rows change."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from realm.edit._color import dc_to_rgb, lab_stats, lab_to_srgb, rgb_to_dc, srgb_to_lab, transfer_lab_stats
from realm.edit._result import EditResult, base_record, check_mask, config_dict
from realm.errors import ConfigError
from realm.scene import GaussianScene

Finish = Literal["matte", "glossy", "metallic"]


def as_float_image(image: Any, *, what: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 or float image -> float32 in [0, 1]; ConfigError for other shapes."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ConfigError(f"{what} has shape {a.shape}, expected (H, W, 3)")
    a = a[..., :3]
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def with_target_sh(
    scene: GaussianScene, mask: Tensor, new_rows: Tensor, record: dict[str, Any], t0: float
) -> EditResult:
    """The scene with the target's SH rows replaced by ``new_rows`` (M, K, 3); every other row and
    every other tensor are bit-identical."""
    sh = scene.sh.clone()
    sh[mask] = new_rows.to(sh)
    out = scene.replace(sh=sh)
    record.update(
        removed_count=0,
        added_count=0,
        modified_count=int(mask.sum()),
        num_gaussians_after=len(out),
    )
    record.setdefault("timings_s", {})["edit"] = time.perf_counter() - t0
    return EditResult(
        scene=out,
        record=record,
        source_index=torch.arange(len(out)),
        modified=mask.detach().cpu().clone(),
    )


# ---------------------------------------------------------------------------------------------- transfer


@dataclass(frozen=True)
class ColorTransferConfig:
    """Colour-statistics transfer (mean/std per CIELAB channel) from a reference image to the target."""

    strength: float = 1.0
    """Blend between the original (0) and fully transferred (1) colours, in Lab."""
    min_std: float = 2.0
    """Floor (Lab units) on the target's own std so a near-flat target is not blown up."""
    weight_by_opacity: bool = True
    """Weight each Gaussian's colour by its opacity when measuring the target's statistics."""
    sh_rest: Literal["scale", "keep", "zero"] = "scale"
    """View-dependent SH (degree >= 1): 'scale' by the L* contrast gain, 'keep', or 'zero' (matte)."""
    max_rest_gain: float = 4.0
    """Upper bound on the 'scale' gain applied to view-dependent SH."""


def color_transfer(
    scene: GaussianScene,
    mask: Tensor,
    reference: Any,
    *,
    reference_mask: np.ndarray | None = None,
    cfg: ColorTransferConfig = ColorTransferConfig(),
) -> EditResult:
    """Match the target's colour statistics to a reference image's (optionally only its masked pixels).

    The target's colours are its SH DC colours (0.5 + C0 * dc, clipped to [0, 1]) seen as sRGB.
    """
    t0 = time.perf_counter()
    mask = check_mask(scene, mask)
    ref = as_float_image(reference, what="reference image")
    pix = ref.reshape(-1, 3)
    if reference_mask is not None:
        rm = np.asarray(reference_mask, bool)
        if rm.shape != ref.shape[:2]:
            raise ConfigError(f"reference mask has shape {rm.shape}, the reference image is {ref.shape[:2]}")
        if not rm.any():
            raise ConfigError("the reference mask selects no pixel")
        pix = ref[rm]
    ref_stats = lab_stats(srgb_to_lab(torch.from_numpy(pix).double()))
    rows = scene.sh[mask].detach().double().cpu()
    lab = srgb_to_lab(dc_to_rgb(rows[:, 0]).clamp(0, 1))
    w = scene.opacities[mask].detach().double().cpu() if cfg.weight_by_opacity else None
    src = lab_stats(lab, w)
    new_lab = transfer_lab_stats(lab, src, ref_stats, min_std=cfg.min_std)
    new_lab = (1 - cfg.strength) * lab + cfg.strength * new_lab
    new = rows.clone()
    new[:, 0] = rgb_to_dc(lab_to_srgb(new_lab).clamp(0, 1))
    gain = float((ref_stats.std[0] / src.std[0].clamp_min(cfg.min_std)).clamp(max=cfg.max_rest_gain))
    gain = 1 + cfg.strength * (gain - 1)
    if cfg.sh_rest == "scale":
        new[:, 1:] *= gain
    elif cfg.sh_rest == "zero":
        new[:, 1:] = 0
    record = base_record("style", scene, mask)
    record.update(
        parameters={
            "mode": "color_transfer",
            "cfg": config_dict(cfg),
            "reference_shape": list(ref.shape),
            "reference_masked": reference_mask is not None,
        },
        source_lab={"mean": src.mean.tolist(), "std": src.std.tolist()},
        reference_lab={"mean": ref_stats.mean.tolist(), "std": ref_stats.std.tolist()},
        sh_rest_gain=gain if cfg.sh_rest == "scale" else None,
    )
    return with_target_sh(scene, mask, new.to(scene.sh), record, t0)


# ---------------------------------------------------------------------------------------------- recolour

# Colour names -> sRGB in [0, 255]. Longer (two-word) names are matched first.
COLOR_NAMES: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 30),
    "crimson": (220, 20, 60),
    "maroon": (128, 0, 0),
    "orange": (245, 130, 30),
    "yellow": (240, 210, 40),
    "gold": (212, 175, 55),
    "golden": (212, 175, 55),
    "olive": (128, 128, 0),
    "lime": (140, 220, 40),
    "green": (40, 160, 60),
    "emerald": (20, 150, 90),
    "teal": (0, 128, 128),
    "turquoise": (64, 210, 200),
    "cyan": (0, 200, 220),
    "sky blue": (120, 190, 235),
    "light blue": (150, 190, 230),
    "navy": (20, 30, 110),
    "navy blue": (20, 30, 110),
    "blue": (40, 80, 200),
    "indigo": (75, 0, 130),
    "purple": (128, 50, 160),
    "violet": (150, 90, 200),
    "magenta": (210, 40, 170),
    "pink": (240, 150, 180),
    "brown": (120, 75, 40),
    "chocolate": (110, 60, 30),
    "tan": (210, 180, 140),
    "beige": (225, 210, 175),
    "cream": (245, 235, 200),
    "ivory": (250, 245, 225),
    "white": (240, 240, 240),
    "silver": (190, 190, 195),
    "grey": (128, 128, 128),
    "gray": (128, 128, 128),
    "charcoal": (55, 55, 60),
    "black": (20, 20, 20),
    "bronze": (170, 110, 50),
    "copper": (185, 100, 60),
    "chrome": (200, 200, 205),
    "wooden": (150, 100, 55),
    "wood": (150, 100, 55),
}
METALLIC_COLORS = frozenset({"gold", "golden", "silver", "bronze", "copper", "chrome"})
FINISH_WORDS: dict[str, Finish] = {
    "matte": "matte",
    "matt": "matte",
    "flat": "matte",
    "dull": "matte",
    "glossy": "glossy",
    "gloss": "glossy",
    "shiny": "glossy",
    "shiny-looking": "glossy",
    "polished": "glossy",
    "lacquered": "glossy",
    "varnished": "glossy",
    "metallic": "metallic",
    "metal": "metallic",
}
DARKER_WORDS = frozenset({"dark", "darker", "deep", "deeper", "darken"})
LIGHTER_WORDS = frozenset({"light", "lighter", "pale", "paler", "bright", "brighter", "pastel", "lighten"})


@dataclass(frozen=True)
class RecolourSpec:
    """What a recolour instruction asks for."""

    rgb: tuple[float, float, float] | None
    """New base colour, sRGB in [0, 1]; None keeps the colours (finish/lightness only)."""
    finish: Finish | None = None
    """Surface finish: 'matte' removes view-dependent colour, 'glossy'/'metallic' boost it."""
    lightness: int = 0
    """Darker (< 0) or lighter (> 0) steps ("dark", "light", ...)."""
    source: str = "builtin"
    """Which parser produced it ('builtin', 'mllm', 'mllm->builtin' after a bad reply)."""
    words: tuple[str, ...] = ()
    """The vocabulary words that were recognised."""


@runtime_checkable
class RecolourParser(Protocol):
    """Turns a recolour instruction into a :class:`RecolourSpec`."""

    name: str

    def parse(self, instruction: str) -> RecolourSpec:
        """Raise ConfigError when the instruction names neither a colour nor a finish nor a lightness."""
        ...


class BuiltinRecolourParser:
    """Rule parser over a small vocabulary (:data:`COLOR_NAMES`, :data:`FINISH_WORDS`, dark/light)."""

    name = "builtin"

    def parse(self, instruction: str) -> RecolourSpec:
        text = instruction.lower()
        words = re.findall(r"[a-z]+(?:-[a-z]+)?", text)
        found: list[str] = []
        rgb: tuple[float, float, float] | None = None
        color_word = None
        joined = " ".join(words)
        # the colour named LAST is the one asked for ("make the white mug gold"); longer names win ties
        best: tuple[int, int, str] | None = None
        for name in COLOR_NAMES:
            for m in re.finditer(rf"\b{re.escape(name)}\b", joined):
                key = (m.end(), len(name), name)
                if best is None or key > best:
                    best = key
        if best is not None:
            color_word = best[2]
            rgb = tuple(c / 255.0 for c in COLOR_NAMES[color_word])  # type: ignore[assignment]
            found.append(color_word)
        finish: Finish | None = None
        for w in words:
            if w in FINISH_WORDS:
                finish = FINISH_WORDS[w]
                found.append(w)
                break
        if finish is None and color_word in METALLIC_COLORS:
            finish = "metallic"
        light_words = color_word.split() if color_word else []
        lightness = 0
        for w in words:
            if w in light_words:
                continue
            if w in DARKER_WORDS:
                lightness -= 1
                found.append(w)
            elif w in LIGHTER_WORDS:
                lightness += 1
                found.append(w)
        if rgb is None and finish is None and lightness == 0:
            raise ConfigError(
                f"recolour instruction {instruction!r} names no known colour, finish or lightness "
                f"(try e.g. 'make it gold', 'paint it matte blue')"
            )
        return RecolourSpec(rgb=rgb, finish=finish, lightness=lightness, source=self.name, words=tuple(found))


RECOLOUR_PROMPT = (
    "You edit the colour of one object in a 3D scene. Turn the user's instruction into JSON with exactly "
    'the keys "rgb" (the new base colour as three integers 0-255 in sRGB, or null to keep the colour), '
    '"finish" (one of "matte", "glossy", "metallic", or null) and "lightness" (an integer, negative for '
    "darker, positive for lighter, 0 if not asked). Reply with the JSON object only.\n"
    "Instruction: {instruction}"
)


class MLLMRecolourParser:
    """Asks a language model for ``{"rgb": [r, g, b], "finish": ..., "lightness": ...}``; on a reply it
    cannot use (no JSON, wrong types, model error) it falls back to the builtin parser.

    ``ask``: a function prompt -> reply text, or a client with ``complete(prompt) -> str`` or
    ``chat(messages) -> str`` (a ``realm.models`` OpenAI-compatible client).
    """

    name = "mllm"

    def __init__(self, ask: Callable[[str], str] | Any, *, fallback: RecolourParser | None = None):
        self._ask = _as_ask(ask)
        self.fallback = fallback or BuiltinRecolourParser()
        self.last_error: str | None = None

    def parse(self, instruction: str) -> RecolourSpec:
        self.last_error = None
        try:
            reply = self._ask(RECOLOUR_PROMPT.format(instruction=instruction))
            return _spec_from_reply(reply)
        except Exception as e:  # any model/network/parse failure -> builtin rules
            self.last_error = f"{type(e).__name__}: {e}"
            spec = self.fallback.parse(instruction)
            return RecolourSpec(spec.rgb, spec.finish, spec.lightness, "mllm->" + spec.source, spec.words)


def make_recolour_parser(mllm: str | None, *, api_key_env: str = "OPENAI_API_KEY") -> RecolourParser:
    """``None``/``"builtin"``/``"sim[:...]"`` -> the builtin rules; an ``http(s)://...[#MODEL]`` spec ->
    the MLLM parser over the models' OpenAI-compatible client (:func:`realm.models.build_chat_client`:
    its timeouts, retries and secret handling), falling back to the rules on bad replies."""
    from realm.models import parse_spec

    ms = parse_spec(mllm or "builtin")
    if ms.kind in ("builtin", "sim"):
        return BuiltinRecolourParser()
    if ms.kind == "http":
        from realm.models import build_chat_client

        return MLLMRecolourParser(build_chat_client(ms, api_key_env=api_key_env))
    raise ConfigError(
        f"recolour parser {mllm!r}: expected builtin, sim or http(s)://HOST[:PORT][/PATH][#MODEL]"
    )


def _as_ask(client: Any) -> Callable[[str], str]:
    for attr in ("complete", "complete_text"):
        fn = getattr(client, attr, None)
        if callable(fn):
            return fn
    chat = getattr(client, "chat", None)
    if callable(chat):
        return lambda prompt: chat([{"role": "user", "content": prompt}])
    if callable(client):
        return client
    raise ConfigError(f"{type(client).__name__} is not a prompt -> text function or a chat client")


def _spec_from_reply(reply: Any) -> RecolourSpec:
    from realm.models import json_objects

    text = reply if isinstance(reply, str) else getattr(reply, "text", str(reply))
    objects = json_objects(text)
    if not objects:
        raise ValueError("no JSON object in the reply")
    obj = objects[0]
    rgb = obj.get("rgb")
    if rgb is not None:
        if not (
            isinstance(rgb, list | tuple) and len(rgb) == 3 and all(isinstance(v, int | float) for v in rgb)
        ):
            raise ValueError(f"rgb {rgb!r} is not three numbers")
        vals = [float(v) for v in rgb]
        if any(v < 0 or v > 255 for v in vals):
            raise ValueError(f"rgb {rgb!r} is outside 0..255")
        scale = 255.0 if any(v > 1 for v in vals) else 1.0
        rgb = tuple(v / scale for v in vals)
    finish = obj.get("finish")
    if finish not in (None, "matte", "glossy", "metallic"):
        raise ValueError(f"finish {finish!r} is not matte/glossy/metallic/null")
    lightness = obj.get("lightness", 0) or 0
    if not isinstance(lightness, int | float):
        raise ValueError(f"lightness {lightness!r} is not a number")
    if rgb is None and finish is None and lightness == 0:
        raise ValueError("the reply asks for no change")
    return RecolourSpec(rgb=rgb, finish=finish, lightness=int(round(lightness)), source="mllm")


@dataclass(frozen=True)
class RecolourConfig:
    """How a :class:`RecolourSpec` is applied to the target's SH."""

    shading_keep: float = 1.0
    """Fraction of each Gaussian's deviation from the target's mean L* that is kept (its shading)."""
    chroma_keep: float = 0.25
    """Fraction of each Gaussian's deviation from the target's mean a*, b* that is kept (its pattern)."""
    lightness_step: float = 18.0
    """L* change per dark/light step."""
    glossy_gain: float = 2.0
    """Factor on view-dependent SH for 'glossy'."""
    metallic_gain: float = 3.0
    """Factor on view-dependent SH for 'metallic' (only has an effect where SH degree >= 1)."""
    weight_by_opacity: bool = True
    """Weight each Gaussian by its opacity when measuring the target's mean colour."""


def recolour(
    scene: GaussianScene,
    mask: Tensor,
    instruction: str | RecolourSpec,
    *,
    parser: RecolourParser | None = None,
    cfg: RecolourConfig = RecolourConfig(),
) -> EditResult:
    """Recolour the target from a text instruction (or a ready :class:`RecolourSpec`)."""
    t0 = time.perf_counter()
    mask = check_mask(scene, mask)
    parser = parser or BuiltinRecolourParser()
    spec = instruction if isinstance(instruction, RecolourSpec) else parser.parse(instruction)
    rows = scene.sh[mask].detach().double().cpu()
    lab = srgb_to_lab(dc_to_rgb(rows[:, 0]).clamp(0, 1))
    w = scene.opacities[mask].detach().double().cpu() if cfg.weight_by_opacity else None
    mean = lab_stats(lab, w).mean
    if spec.rgb is not None:
        goal = srgb_to_lab(torch.tensor(spec.rgb, dtype=torch.float64))
        keep = torch.tensor([cfg.shading_keep, cfg.chroma_keep, cfg.chroma_keep], dtype=torch.float64)
    else:
        goal, keep = mean.clone(), torch.ones(3, dtype=torch.float64)
    goal[0] = (goal[0] + spec.lightness * cfg.lightness_step).clamp(0, 100)
    new_lab = goal + (lab - mean) * keep
    new = rows.clone()
    new[:, 0] = rgb_to_dc(lab_to_srgb(new_lab).clamp(0, 1))
    gain = {None: 1.0, "matte": 0.0, "glossy": cfg.glossy_gain, "metallic": cfg.metallic_gain}[spec.finish]
    new[:, 1:] *= gain
    record = base_record("style", scene, mask)
    record.update(
        parameters={
            "mode": "recolour",
            "instruction": instruction if isinstance(instruction, str) else None,
            "parser": getattr(parser, "name", type(parser).__name__),
            "cfg": config_dict(cfg),
        },
        spec={
            "rgb": list(spec.rgb) if spec.rgb is not None else None,
            "finish": spec.finish,
            "lightness": spec.lightness,
            "source": spec.source,
            "words": list(spec.words),
        },
        sh_rest_gain=gain,
    )
    return with_target_sh(scene, mask, new.to(scene.sh), record, t0)
