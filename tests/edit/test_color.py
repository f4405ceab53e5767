"""sRGB <-> CIELAB and colour statistics."""

from __future__ import annotations

import torch

from realm.edit._color import dc_to_rgb, lab_stats, lab_to_srgb, rgb_to_dc, srgb_to_lab, transfer_lab_stats


def test_lab_round_trip_and_known_values():
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(5000, 3, generator=g, dtype=torch.float64)
    rgb[:10] = torch.tensor([0.0, 0.0, 0.0])  # black and near-black hit the linear branches
    rgb[10:20] = 0.002
    assert torch.allclose(lab_to_srgb(srgb_to_lab(rgb)), rgb, atol=1e-9)
    white = srgb_to_lab(torch.ones(3, dtype=torch.float64))
    assert torch.allclose(white, torch.tensor([100.0, 0.0, 0.0], dtype=torch.float64), atol=1e-2)
    # reference values (sRGB red and mid-grey), e.g. from Bruce Lindbloom's calculator
    red = srgb_to_lab(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(red, torch.tensor([53.24, 80.09, 67.20], dtype=torch.float64), atol=0.05)
    grey = srgb_to_lab(torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64))
    assert abs(float(grey[0]) - 53.39) < 0.05 and grey[1:].abs().max() < 1e-2
    assert srgb_to_lab(rgb.float()).dtype == torch.float32


def test_dc_round_trip_and_stat_transfer():
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(100, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(dc_to_rgb(rgb_to_dc(rgb)), rgb)
    lab = srgb_to_lab(rgb)
    ref = srgb_to_lab(torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.3 + 0.6)
    out = transfer_lab_stats(lab, lab_stats(lab), lab_stats(ref), min_std=0.1)
    got, want = lab_stats(out), lab_stats(ref)
    assert torch.allclose(got.mean, want.mean, atol=1e-9) and torch.allclose(got.std, want.std, atol=1e-9)
    w = torch.zeros(100, dtype=torch.float64)
    w[:3] = 1.0
    assert torch.allclose(lab_stats(lab, w).mean, lab[:3].mean(0))
