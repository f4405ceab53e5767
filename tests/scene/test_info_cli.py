"""``realm info``: pretty and JSON summaries of real and synthetic scene paths."""

from __future__ import annotations

import json

import numpy as np

from realm.cli import main
from realm.scene import write_colmap, write_ply


def _json(capsys, *args) -> dict:
    assert main(["info", *map(str, args), "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on one line
    return json.loads(out)


def test_cup(data_dir, capsys):
    s = _json(capsys, data_dir / "cup_colmap")
    assert s["format"] == "colmap" and s["gaussians"] is None and s["points"] == 9262
    c = s["cameras"]
    assert c["count"] == 77 and c["resolutions"] == [{"width": 800, "height": 600, "count": 77}]
    assert c["distortion_models"] == {"SIMPLE_PINHOLE": 77} and c["distinct_intrinsics"] == 77
    assert c["intrinsics_summary"]["cx"] == {"min": 400, "median": 400, "max": 400}
    assert s["bounds"]["of"] == "sfm_points"
    assert main(["info", str(data_dir / "cup_colmap")]) == 0
    pretty = capsys.readouterr().out
    assert "cameras: 77" in pretty and "800x600 (77)" in pretty and "sfm points: 9,262" in pretty


def test_fox(data_dir, capsys):
    s = _json(capsys, data_dir / "fox")
    c = s["cameras"]
    assert s["format"] == "transforms.json" and c["count"] == 67
    assert c["resolutions"] == [{"width": 1080, "height": 1920, "count": 67}]
    (it,) = c["intrinsics"]
    assert (it["fx"], it["fy"], it["cx"], it["cy"], it["count"]) == (1375.52, 1374.49, 554.558, 965.268, 67)
    assert it["distortion"]["model"] == "OPENCV" and it["distortion"]["p2"] == 0.00015575
    assert s["bounds"]["of"] == "camera_centers"


def test_gaussian_scene_and_errors(tmp_path, capsys, make_scene, make_cameras):
    scene = make_scene(n=40, sh_degree=3)
    write_ply(tmp_path / "point_cloud.ply", scene)
    write_colmap(tmp_path / "sparse" / "0", make_cameras(c=3))
    s = _json(capsys, tmp_path)
    assert (
        s["format"] == "3dgs-ply+colmap"
        and s["gaussians"]["count"] == 40
        and s["gaussians"]["sh_degree"] == 3
    )
    assert s["bounds"]["of"] == "gaussians"
    assert np.allclose(s["bounds"]["min"], scene.means.min(0).values.numpy())
    assert np.allclose(s["bounds"]["max"], scene.means.max(0).values.numpy())
    assert s["cameras"]["distortion_models"] == {"PINHOLE": 3} and len(s["cameras"]["intrinsics"]) == 3
    assert main(["info", str(tmp_path)]) == 0
    assert "gaussians: 40  SH degree 3" in capsys.readouterr().out
    assert main(["info", str(tmp_path / "missing")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("realm info: error: ") and "no such file or folder" in err and err.count("\n") == 1
    assert main(["info", str(tmp_path), "--check-images"]) == 1
    assert "3 of 3 images the cameras reference are missing" in capsys.readouterr().err
