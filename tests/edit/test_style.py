"""Style edits: colour transfer, text recolour (builtin + MLLM parser), the classical 2D editor and the
SH optimisation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _edit_scene import assert_untouched

from realm.edit import (
    BuiltinRecolourParser,
    ClassicalEditorConfig,
    ClassicalImageEditor,
    MLLMRecolourParser,
    StyleOptConfig,
    color_transfer,
    optimize_style,
    recolour,
    srgb_to_lab,
)
from realm.edit._optimize import masked_bilateral
from realm.errors import ConfigError


def _target_lab(scene, mask):
    rgb = (0.5 + 0.28209479177387814 * scene.sh[mask, 0].double()).clamp(0, 1)
    return srgb_to_lab(rgb)


def test_color_transfer_matches_reference_statistics(scene, target_mask):
    rng = np.random.default_rng(0)
    ref = np.clip(rng.normal([0.2, 0.5, 0.9], 0.05, size=(20, 30, 3)), 0, 1)
    res = color_transfer(scene, target_mask, ref)
    assert_untouched(scene, res)
    assert torch.equal(res.modified, target_mask)
    got = _target_lab(res.scene, target_mask)
    want = srgb_to_lab(torch.tensor(ref.reshape(-1, 3)))
    w = scene.opacities[target_mask].double()
    mean = (got * w[:, None]).sum(0) / w.sum()
    assert torch.allclose(mean, want.mean(0), atol=3.0)  # Lab units (gamut clipping costs a little)
    # everything but the SH of the target is untouched, even inside the target
    for name in ("means", "quats", "log_scales", "opacity_logits"):
        assert torch.equal(getattr(res.scene, name), getattr(scene, name))
    gain = res.record["sh_rest_gain"]
    assert torch.allclose(res.scene.sh[target_mask, 1:], scene.sh[target_mask, 1:] * gain, atol=1e-6)
    uint8 = color_transfer(scene, target_mask, (ref * 255).astype(np.uint8))
    assert torch.allclose(uint8.scene.sh, res.scene.sh, atol=0.05)
    with pytest.raises(ConfigError):
        color_transfer(scene, target_mask, np.zeros((4, 4)))


@pytest.mark.parametrize(
    "text, color, finish, lightness",
    [
        ("make it gold", "gold", "metallic", 0),
        ("paint it matte blue", "blue", "matte", 0),
        ("make the white mug red", "red", None, 0),
        ("turn it dark green and glossy", "green", "glossy", -1),
        ("Light blue, please!", "light blue", None, 0),
        ("navy blue", "navy blue", None, 0),
        ("make it shiny", None, "glossy", 0),
        ("a bit lighter", None, None, 1),
    ],
)
def test_builtin_parser(text, color, finish, lightness):
    from realm.edit._appearance import COLOR_NAMES

    spec = BuiltinRecolourParser().parse(text)
    assert spec.rgb == (None if color is None else tuple(c / 255 for c in COLOR_NAMES[color]))
    assert spec.finish == finish and spec.lightness == lightness


def test_builtin_parser_rejects_nonsense():
    with pytest.raises(ConfigError, match="names no known colour"):
        BuiltinRecolourParser().parse("make it nicer")


def test_recolour_sets_colour_and_finish(scene, target_mask):
    res = recolour(scene, target_mask, "paint it matte blue")
    assert_untouched(scene, res)
    lab = _target_lab(res.scene, target_mask)
    blue = srgb_to_lab(torch.tensor([40 / 255, 80 / 255, 200 / 255], dtype=torch.float64))
    assert (lab.mean(0) - blue).norm() < 6.0
    assert bool((res.scene.sh[target_mask, 1:] == 0).all())  # matte: view-dependent colour removed
    gold = recolour(scene, target_mask, "make it gold")
    assert torch.allclose(gold.scene.sh[target_mask, 1:], 3.0 * scene.sh[target_mask, 1:])
    assert gold.record["spec"]["finish"] == "metallic"
    darker = recolour(scene, target_mask, "make it darker")
    assert (
        _target_lab(darker.scene, target_mask)[:, 0].mean()
        < _target_lab(scene, target_mask)[:, 0].mean() - 10
    )


def test_mllm_parser_uses_json_and_falls_back():
    calls = []

    def good(prompt: str) -> str:
        calls.append(prompt)
        return 'Sure! {"rgb": [255, 128, 0], "finish": "glossy", "lightness": 0}'

    p = MLLMRecolourParser(good)
    spec = p.parse("make it tangerine")
    assert spec.source == "mllm" and spec.finish == "glossy"
    assert np.allclose(spec.rgb, (1.0, 128 / 255, 0.0)) and "tangerine" in calls[0]

    class Chat:
        def chat(self, messages):
            return json.dumps({"rgb": [0.1, 0.2, 0.3], "finish": None})

    assert np.allclose(MLLMRecolourParser(Chat()).parse("x").rgb, (0.1, 0.2, 0.3))
    for bad in ("no json here", '{"rgb": [1, 2], "finish": null}', '{"rgb": [1, 2, 3], "finish": "sparkly"}'):
        p = MLLMRecolourParser(lambda _prompt, b=bad: b)
        spec = p.parse("paint it matte blue")
        assert spec.source == "mllm->builtin" and spec.finish == "matte" and p.last_error

    def boom(_prompt):
        raise TimeoutError("server down")

    assert MLLMRecolourParser(boom).parse("make it gold").source == "mllm->builtin"


def test_classical_editor_changes_only_masked_pixels():
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, size=(24, 32, 3)).astype(np.float32)
    mask = np.zeros((24, 32), bool)
    mask[5:15, 8:20] = True
    ed = ClassicalImageEditor(rgb=(0.9, 0.8, 0.1))
    out = ed.edit(img, mask)
    assert np.array_equal(out[~mask], img[~mask])
    lab_in = srgb_to_lab(torch.tensor(out[mask], dtype=torch.float64))
    gold = srgb_to_lab(torch.tensor([0.9, 0.8, 0.1], dtype=torch.float64))
    assert (lab_in.mean(0) - gold).norm() < 5
    # texture flattening: smoothing lowers the masked region's pixel-to-pixel variation
    flat = masked_bilateral(img, mask, radius=2, sigma_space=2.0, sigma_color=1.0)
    assert (
        np.abs(np.diff(flat[mask].reshape(10, 12, 3), axis=1)).mean()
        < 0.5 * np.abs(np.diff(img[mask].reshape(10, 12, 3), axis=1)).mean()
    )
    assert np.array_equal(flat[~mask], img[~mask])
    with pytest.raises(ConfigError):
        ClassicalImageEditor()
    ref = ClassicalImageEditor(reference=np.full((4, 4, 3), 0.2), cfg=ClassicalEditorConfig(smooth_radius=0))
    assert np.allclose(ref.edit(img, mask)[mask].mean(0), 0.2, atol=0.03)


def test_optimize_style_fits_only_the_target_sh(scene, target_mask, cameras):
    from realm.edit._optimize import pick_views, target_weight
    from realm.render import render

    ed = ClassicalImageEditor(rgb=(0.95, 0.85, 0.1))
    cfg = StyleOptConfig(steps=30, lr=0.15, num_views=2, views_per_step=1, resolution=48, progress=False)
    res = optimize_style(scene, target_mask, cameras, ed, cfg=cfg)
    assert_untouched(scene, res)
    for name in ("means", "quats", "log_scales", "opacity_logits"):
        assert torch.equal(getattr(res.scene, name), getattr(scene, name))
    rec = res.record
    assert rec["loss_final_all_views"] < 0.2 * rec["loss_first"], rec
    # the target now renders (in its footprint) with the edited images' colour
    cams = pick_views(cameras, 2, 48)
    foot = target_weight(scene, target_mask, cams) > 0.9
    with torch.no_grad():
        before = render(scene, cams, depth="none").colors
        after = render(res.scene, cams, depth="none").colors
    goal = np.stack([ed.edit(before[c].numpy(), foot[c].numpy()) for c in range(2)])
    goal_mean = torch.tensor(goal)[foot].mean(0)
    err_after = (after[foot].mean(0) - goal_mean).abs().max()
    err_before = (before[foot].mean(0) - goal_mean).abs().max()
    assert err_before > 0.5 and err_after < 0.15 * err_before, (err_before, err_after)


def test_mllm_recolour_parser_uses_the_models_client(fake_openai, monkeypatch):
    """The edit commands' text parsing goes through realm.models' OpenAI-compatible client (a local
    fake server here): the model named after '#', the key from the environment, the tolerant reader."""
    from realm.edit import make_recolour_parser

    replies = iter(
        [
            '{"rgb": [0, 128, 128], "finish": "matte", "lightness": 0}',
            "Sure! ```json\n{'rgb': [255, 215, 0], 'finish': 'metallic',}\n``` hope that helps",
            "I cannot do colours.",
        ]
    )
    server = fake_openai(lambda body: next(replies), model="tiny")
    monkeypatch.setenv("REALM_TEST_KEY", "sekret")
    parser = make_recolour_parser(server.url + "#tiny", api_key_env="REALM_TEST_KEY")
    spec = parser.parse("make it teal-ish")
    assert (
        spec.source == "mllm" and spec.finish == "matte" and np.allclose(spec.rgb, (0, 128 / 255, 128 / 255))
    )
    req = server.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sekret"
    assert req["json"]["model"] == "tiny" and "make it teal-ish" in req["json"]["messages"][0]["content"]
    gold = parser.parse("make it gold")  # Python-literal JSON in a code fence, a trailing comma
    assert (
        gold.source == "mllm" and gold.finish == "metallic" and np.allclose(gold.rgb, (1.0, 215 / 255, 0.0))
    )
    fallback = parser.parse("paint it matte blue")  # no JSON: the builtin rules answer
    assert fallback.source.startswith("mllm->") and parser.last_error is not None
    assert isinstance(make_recolour_parser(None), BuiltinRecolourParser)
    assert isinstance(make_recolour_parser("sim"), BuiltinRecolourParser)
    assert isinstance(make_recolour_parser("BUILTIN"), BuiltinRecolourParser)
    with pytest.raises(ConfigError):
        make_recolour_parser("ftp://nope")
