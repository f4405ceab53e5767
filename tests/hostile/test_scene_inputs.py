"""Broken scene folders: every case is a one-line error naming the file and its problem (never a
traceback, never 'absent'); the documented clean-ups are accepted and counted."""

from __future__ import annotations

import json

import pytest
from _broken import ACCEPTED, ARRAY_CASES, N_GAUSSIANS, SCENE_CASES, build_case, png_declaring, write_base
from _cli import assert_clean_failure, files_under, run_cli


@pytest.mark.parametrize("case", SCENE_CASES, ids=[c.name for c in SCENE_CASES])
def test_broken_scene_is_a_one_line_error(case, tmp_path):
    folder = build_case(case, tmp_path / "scene")
    before = files_under(tmp_path)
    ran = run_cli(["info", folder])
    assert_clean_failure(ran, "info", expect=case.expect, culprit=case.culprit)
    assert files_under(tmp_path) == before  # nothing written


@pytest.mark.parametrize(
    "case", [c for c in SCENE_CASES if c.name in ("tj-huge-camera", "cb-huge-camera", "ply-huge-count")]
)
def test_render_refuses_before_allocating(case, tmp_path):
    folder = build_case(case, tmp_path / "scene")
    out = tmp_path / "out" / "view.png"
    ran = run_cli(["render", folder, "--view", "0", "--out", out, "--backend", "torch", "--device", "cpu"])
    assert_clean_failure(ran, "render", expect=case.expect, culprit=case.culprit)
    assert not out.parent.exists()


@pytest.mark.parametrize("name", sorted(ACCEPTED))
def test_accepted_inputs_are_read_and_counted(name, tmp_path):
    brk, note = ACCEPTED[name]
    folder = write_base(tmp_path / "scene")
    brk(folder)
    ran = run_cli(["info", "--json", folder])
    assert ran.rc == 0, ran.err
    summary = json.loads(ran.out)  # standard JSON (no NaN): json.loads would accept NaN, so check below
    assert "NaN" not in ran.out and "Infinity" not in ran.out
    if note:
        assert any(note in n for n in summary["notes"]), summary["notes"]
        assert summary["gaussians"]["dropped_invalid"] == 2
    else:
        assert summary["gaussians"]["count"] == 0 and summary["bounds"]["of"] != "gaussians"


def test_rich_markup_in_a_path_is_printed_verbatim(tmp_path):
    folder = write_base(tmp_path / "a[/bold]b[red]")
    ran = run_cli(["info", folder])
    assert ran.rc == 0, ran.err
    assert "a[/bold]b[red]" in ran.out


def test_control_characters_in_a_file_name_are_escaped(tmp_path):
    folder = tmp_path / "bad\x1b[31mname"
    folder.mkdir()
    (folder / "point_cloud.ply").write_bytes(b"junk")
    ran = run_cli(["info", folder])
    line = assert_clean_failure(ran, "info", expect="not a PLY file", culprit="point_cloud.ply")
    assert "\\x1b[31m" in line


@pytest.mark.parametrize("name", sorted(ARRAY_CASES))
def test_broken_mask_for_edit_is_a_one_line_error(name, tmp_path):
    make, expect = ARRAY_CASES[name]
    folder = write_base(tmp_path / "scene")
    mask = tmp_path / "mask3d.npy"
    make(mask)
    out = tmp_path / "out"
    ran = run_cli(["edit", "remove", folder, "--mask", mask, "--out", out, "--views", "1"])
    assert_clean_failure(ran, "edit", expect=expect, culprit="mask3d.npy")
    assert not out.exists()


@pytest.mark.parametrize("name", sorted(ARRAY_CASES))
def test_broken_features_for_render_are_a_one_line_error(name, tmp_path):
    make, expect = ARRAY_CASES[name]
    folder = write_base(tmp_path / "scene")
    feats = tmp_path / "feats.npy"
    make(feats)
    out = tmp_path / "o" / "f.png"
    ran = run_cli(
        ["render", folder, "--features", feats, "--out", out, "--backend", "torch", "--device", "cpu"]
    )
    assert_clean_failure(ran, "render", expect=expect, culprit="feats.npy")
    assert not out.parent.exists()


def test_pickled_object_in_a_pt_file_is_refused(tmp_path):
    import torch

    folder = write_base(tmp_path / "scene")
    pt = tmp_path / "feats.pt"
    torch.save(_Evil(), pt)
    ran = run_cli(["render", folder, "--features", pt, "--out", tmp_path / "f.png", "--backend", "torch"])
    assert_clean_failure(ran, "render", expect="unreadable tensor file", culprit="feats.pt")


class _Evil:
    """A class torch.load(weights_only=True) must refuse to build."""


MASK_FOLDER_CASES = {
    "mask-png-bomb": (
        lambda d: (d / "0000.png").write_bytes(png_declaring(60000, 60000)),
        "larger than",
        "0000.png",
    ),
    "mask-png-garbage": (lambda d: (d / "0000.png").write_bytes(b"nope"), "cannot read image", "0000.png"),
    "masks-json-deep": (
        lambda d: (d / "masks.json").write_bytes(b"[" * 50_000),
        "nested deeper",
        "masks.json",
    ),
    "masks-json-list": (
        lambda d: (d / "masks.json").write_text("[1, 2]"),
        "expected a JSON object",
        "masks.json",
    ),
}


@pytest.mark.parametrize("name", sorted(MASK_FOLDER_CASES))
def test_broken_mask_folder_for_field_build_is_a_one_line_error(name, tmp_path):
    from PIL import Image

    make, expect, culprit = MASK_FOLDER_CASES[name]
    folder = write_base(tmp_path / "scene")
    masks = tmp_path / "masks"
    masks.mkdir()
    for i in range(3):
        Image.new("L", (32, 24), i).save(masks / f"{i:04d}.png")
    make(masks)
    out = tmp_path / "field"
    ran = run_cli(
        ["field", "build", folder, "--masks", masks, "--out", out, "--device", "cpu", "--backend", "torch"]
    )
    assert_clean_failure(ran, "field", expect=expect, culprit=culprit)
    assert not out.exists()


def test_render_scale_is_bounded_before_allocating(tmp_path):
    folder = write_base(tmp_path / "scene")
    ran = run_cli(["render", folder, "--scale", "1000", "--out", tmp_path / "o" / "x.png"])
    assert_clean_failure(ran, "render", expect="outside 1..16384", culprit="--scale 1000")
    assert not (tmp_path / "o").exists()


def _field(folder, *, meta=None, tensors=None):
    import torch

    from realm.field import IdentityField

    IdentityField(torch.randn(N_GAUSSIANS, 4), torch.randn(3, 4), torch.zeros(3)).save(folder)
    if meta is not None:
        data = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
        (folder / "field.json").write_bytes(data)
    if tensors is not None:
        torch.save(tensors, folder / "tensors.pt")


def _good_meta(**kw):
    return {"format": "realm-identity-field", "version": 1, "num_gaussians": N_GAUSSIANS, **kw}


FIELD_CASES = {
    "field-json-garbage": (dict(meta=b"{oops"), "malformed JSON", "field.json"),
    "field-json-list": (dict(meta=[1, 2]), "expected a JSON object", "field.json"),
    "field-json-bad-count": (
        dict(meta=_good_meta(num_gaussians="many")),
        "non-negative integers",
        "field.json",
    ),
    "field-tensors-not-a-dict": (dict(tensors=[1, 2, 3]), "expected a dict of tensors", "tensors.pt"),
    "field-tensors-pickle": (dict(tensors={"features": _Evil()}), "unreadable tensors", "tensors.pt"),
    "field-tensors-shapes": (dict(tensors="shapes"), "inconsistent tensor shapes", "tensors.pt"),
    "field-tensors-nan": (dict(tensors="nan"), "non-finite", "tensors.pt"),
    "field-count-mismatch": (dict(meta=_good_meta(num_gaussians=7)), "field.json says 7", "tensors.pt"),
}


@pytest.mark.parametrize("name", sorted(FIELD_CASES))
def test_broken_field_for_query_is_a_one_line_error(name, tmp_path):
    import torch

    kw, expect, culprit = FIELD_CASES[name]
    kw = dict(kw)
    if kw.get("tensors") == "shapes":
        kw["tensors"] = {
            "features": torch.zeros(N_GAUSSIANS, 4),
            "weight": torch.zeros(3, 5),
            "bias": torch.zeros(3),
        }
    elif kw.get("tensors") == "nan":
        kw["tensors"] = {
            "features": torch.full((N_GAUSSIANS, 4), float("nan")),
            "weight": torch.zeros(3, 4),
            "bias": torch.zeros(3),
        }
    folder = write_base(tmp_path / "scene")
    _field(tmp_path / "field", **kw)
    out = tmp_path / "q"
    ran = run_cli(
        [
            "query",
            folder,
            "the mug",
            "--field",
            tmp_path / "field",
            "--mllm",
            "sim",
            "--out",
            out,
            "--device",
            "cpu",
        ]
    )
    assert_clean_failure(ran, "query", expect=expect, culprit=culprit)
    assert not out.exists()
