"""3DGS PLY: reading the INRIA / gsplat / nerfstudio layouts, byte-exact round trips, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from realm.errors import ConfigError, SceneFormatError
from realm.scene import GaussianScene, read_ply, read_ply_points, write_ply
from realm.scene._gaussians import SH_C0
from realm.scene._ply import read_ply_vertices


# ------------------------------------------------------------------ independent writers of each layout
def _header(
    n: int, props: list[tuple[str, str]], fmt: str = "binary_little_endian", extra: list[str] = ()
) -> bytes:
    lines = [
        "ply",
        f"format {fmt} 1.0",
        *extra,
        f"element vertex {n}",
        *[f"property {t} {p}" for p, t in props],
    ]
    return ("\n".join([*lines, "end_header"]) + "\n").encode()


def _inria_file(scene: GaussianScene, normals: np.ndarray) -> bytes:
    """What the original 3DGS ``save_ply`` writes (plyfile, all float32, normals, channel-major f_rest)."""
    n, k = scene.sh.shape[:2]
    sh = scene.sh.numpy()
    f_dc = sh[:, 0, :]
    f_rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, -1)  # features_rest.transpose(1, 2).flatten(1)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))] + ["opacity", "scale_0", "scale_1", "scale_2"]
    names += ["rot_0", "rot_1", "rot_2", "rot_3"]
    cols = [scene.means.numpy(), normals, f_dc, f_rest, scene.opacity_logits.numpy()[:, None]]
    cols += [scene.log_scales.numpy(), scene.quats.numpy()]
    data = np.concatenate(cols, axis=1).astype("<f4")
    return _header(n, [(p, "float") for p in names]) + data.tobytes()


def _nerfstudio_file(scene: GaussianScene, rgb_mode: bool = False) -> bytes:
    """What nerfstudio's ``ns-export gaussian-splat`` writes: one value at a time, normals as zeros, and in
    ``rgb`` colour mode uchar ``red green blue`` instead of SH coefficients."""
    n, k = scene.sh.shape[:2]
    cols: dict[str, np.ndarray] = {c: scene.means.numpy()[:, i] for i, c in enumerate("xyz")}
    cols.update({c: np.zeros(n, np.float32) for c in ("nx", "ny", "nz")})
    if rgb_mode:
        colors = np.clip(0.5 + SH_C0 * scene.sh[:, 0].numpy(), 0, 1)
        for i, c in enumerate(("red", "green", "blue")):
            cols[c] = (colors[:, i] * 255).astype(np.uint8)
    else:
        for i in range(3):
            cols[f"f_dc_{i}"] = scene.sh[:, 0, i].numpy()
        rest = scene.sh[:, 1:].transpose(1, 2).reshape(n, -1).numpy()
        for i in range(rest.shape[1]):
            cols[f"f_rest_{i}"] = rest[:, i]
    cols["opacity"] = scene.opacity_logits.numpy()
    cols.update({f"scale_{i}": scene.log_scales[:, i].numpy() for i in range(3)})
    cols.update({f"rot_{i}": scene.quats[:, i].numpy() for i in range(4)})
    out = [_header(n, [(c, "uchar" if v.dtype == np.uint8 else "float") for c, v in cols.items()])]
    for i in range(n):
        for v in cols.values():
            out.append(v[i].tobytes() if v.dtype == np.uint8 else np.float32(v[i]).tobytes())
    return b"".join(out)


def _roundtrip_bytes(tmp_path: Path, original: bytes) -> tuple[GaussianScene, bytes]:
    src, dst = tmp_path / "in.ply", tmp_path / "out.ply"
    src.write_bytes(original)
    scene = read_ply(src)
    write_ply(dst, scene)
    return scene, dst.read_bytes()


# ------------------------------------------------------------------ layouts
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_gsplat_exporter_file_reads_right_and_round_trips_bit_exact(tmp_path, make_scene, degree):
    exporter = pytest.importorskip("gsplat.exporter")
    s = make_scene(n=33, sh_degree=degree, seed=degree)
    path = tmp_path / "gsplat.ply"
    original = exporter.export_splats(
        s.means,
        s.log_scales,
        s.quats,
        s.opacity_logits,
        s.sh[:, :1],
        s.sh[:, 1:],
        format="ply",
        save_to=str(path),
    )
    got = read_ply(path)
    assert got.meta["ply_layout"] == "gsplat" and got.sh_degree == degree and not got.attributes
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(got, name), getattr(s, name)), name
    out = tmp_path / "out.ply"
    write_ply(out, got)
    assert out.read_bytes() == original
    write_ply(out, s, layout="gsplat")  # a scene that was never read writes the same file
    assert out.read_bytes() == original


def test_inria_file_keeps_normals_and_maps_f_rest_channel_major(tmp_path, make_scene):
    s = make_scene(n=20, sh_degree=3)
    n = s.num_gaussians
    sh = s.sh.clone()
    c, j = np.meshgrid(np.arange(3), np.arange(15), indexing="ij")
    sh[:, 1:, :] = torch.from_numpy((1000.0 * c + j).T.astype(np.float32))  # sh[:, 1+j, c] = 1000c + j
    s = s.replace(sh=sh)
    normals = np.random.default_rng(1).normal(size=(n, 3)).astype(np.float32)
    original = _inria_file(s, normals)
    got, rewritten = _roundtrip_bytes(tmp_path, original)
    assert rewritten == original
    assert got.meta["ply_layout"] == "inria" and got.sh_degree == 3
    assert np.array_equal(got.attributes["normals"].numpy(), normals)
    # f_rest_{c*15+j} is coefficient j+1 of channel c
    _, vertex = read_ply_vertices(tmp_path / "in.ply")
    assert vertex["f_rest_16"][0] == 1001.0  # channel 1, coefficient 2
    assert got.sh[0, 2, 1].item() == 1001.0 and got.sh[0, 15, 2].item() == 2014.0
    assert torch.equal(got.sh, s.sh) and torch.equal(got.means, s.means)


@pytest.mark.parametrize("rgb_mode", [False, True])
def test_nerfstudio_file_round_trips_bit_exact(tmp_path, make_scene, rgb_mode):
    s = make_scene(n=25, sh_degree=0 if rgb_mode else 2, seed=3)
    original = _nerfstudio_file(s, rgb_mode)
    got, rewritten = _roundtrip_bytes(tmp_path, original)
    assert rewritten == original
    assert torch.equal(got.quats, s.quats) and torch.equal(got.log_scales, s.log_scales)
    if rgb_mode:
        assert got.meta["ply_layout"] == "nerfstudio-rgb"
        expected = (np.clip(0.5 + SH_C0 * s.sh[:, 0].numpy(), 0, 1) * 255).astype(np.uint8) / 255.0
        assert np.allclose(got.base_colors.numpy(), expected, atol=1e-6)
    else:
        assert got.meta["ply_layout"] == "inria" and torch.equal(got.sh, s.sh)
        assert torch.count_nonzero(got.attributes["normals"]) == 0


def test_custom_layout_with_extras_comments_big_endian_and_crlf_round_trips(tmp_path):
    rng = np.random.default_rng(7)
    n = 17
    props = [("rot_0", "float"), ("rot_1", "float"), ("rot_2", "float"), ("rot_3", "float"), ("x", "float")]
    props += [("y", "float"), ("z", "float"), ("segment", "int"), ("opacity", "float"), ("f_dc_0", "float")]
    props += [("f_dc_1", "float"), ("f_dc_2", "float"), ("weight", "double"), ("scale_0", "float")]
    props += [
        ("scale_1", "float"),
        ("scale_2", "float"),
        ("red", "uchar"),
        ("green", "uchar"),
        ("blue", "uchar"),
    ]
    props += [("label", "ushort"), ("nx", "float")] + [(f"f_rest_{i}", "float32") for i in range(9)]
    types = {"float": ">f4", "float32": ">f4", "double": ">f8", "int": ">i4", "uchar": "u1", "ushort": ">u2"}
    dtype = np.dtype([(p, types[t]) for p, t in props])
    data = np.zeros(n, dtype)
    for p, t in props:
        data[p] = rng.integers(0, 200, n) if t in ("int", "uchar", "ushort") else rng.normal(size=n)
    lines = ["ply", "format binary_big_endian 1.0", "comment made by a test", "obj_info anything"]
    lines += [f"element vertex {n}", *[f"property {t} {p}" for p, t in props], "element face 0"]
    lines += ["property list uchar int vertex_indices", "end_header"]
    original = ("\r\n".join(lines) + "\r\n").encode() + data.tobytes()
    got, rewritten = _roundtrip_bytes(tmp_path, original)
    assert rewritten == original
    assert got.meta["ply_layout"] == "custom" and got.sh_degree == 1
    assert got.attributes["segment"].dtype == torch.int32 and got.attributes["weight"].dtype == torch.float64
    assert np.array_equal(got.attributes["label"].numpy(), data["label"])
    assert np.array_equal(
        got.means.numpy(), np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float32)
    )
    assert set(got.attributes) == {
        "segment",
        "weight",
        "red",
        "green",
        "blue",
        "label",
        "nx",
    }  # nx alone: no normals


def test_ascii_ply_reads_same_values_as_binary(tmp_path, make_scene):
    s = make_scene(n=6, sh_degree=1)
    binary = tmp_path / "b.ply"
    write_ply(binary, s)

    _, v = read_ply_vertices(binary)
    props = [(p, "float") for p in v.dtype.names]
    rows = "\n".join(" ".join(repr(float(x)) for x in row) for row in v.tolist())
    (tmp_path / "a.ply").write_bytes(_header(len(v), props, fmt="ascii") + rows.encode() + b"\n")
    got = read_ply(tmp_path / "a.ply")
    assert torch.equal(got.sh, s.sh) and torch.equal(got.means, s.means) and torch.equal(got.quats, s.quats)
    write_ply(tmp_path / "c.ply", got)  # an ASCII source is written back as binary
    assert (tmp_path / "c.ply").read_bytes() == binary.read_bytes()


# ------------------------------------------------------------------ writing changed scenes
def test_changed_scene_writes_fitting_layout(tmp_path, make_scene):
    s = make_scene(n=30, sh_degree=3)
    normals = np.random.default_rng(2).normal(size=(30, 3)).astype(np.float32)
    src = tmp_path / "in.ply"
    src.write_bytes(_inria_file(s, normals))
    got = read_ply(src)
    keep = torch.arange(30) % 3 == 0
    sub = got.subset(keep)
    write_ply(tmp_path / "sub.ply", sub)  # same header, new vertex count
    back = read_ply(tmp_path / "sub.ply")
    assert back.num_gaussians == 10 and torch.equal(back.sh, s.sh[keep])
    assert torch.equal(back.attributes["normals"], torch.from_numpy(normals)[keep])
    # lower SH degree and a new int64 attribute: the recorded header no longer fits -> INRIA layout + extras
    low = got.replace(
        sh=got.sh[:, :4].contiguous(), attributes={**got.attributes, "instance_id": torch.arange(30)}
    )
    write_ply(tmp_path / "low.ply", low)
    back = read_ply(tmp_path / "low.ply")
    assert back.sh_degree == 1 and back.meta["ply_layout"] == "custom" and torch.equal(back.sh, s.sh[:, :4])
    assert back.attributes["instance_id"].dtype == torch.int32
    assert torch.equal(back.attributes["instance_id"].long(), torch.arange(30))
    feats = got.replace(attributes={"feat": torch.rand(30, 2, dtype=torch.float64)})
    write_ply(tmp_path / "feat.ply", feats)
    back = read_ply(tmp_path / "feat.ply")
    assert torch.equal(back.attributes["feat_1"], feats.attributes["feat"][:, 1])


def test_write_is_atomic_and_refuses_unwritable_attributes(tmp_path, make_scene):
    s = make_scene(n=5, sh_degree=0)
    out = tmp_path / "scene.ply"
    write_ply(out, s)
    before = out.read_bytes()
    bad = s.replace(attributes={"c": torch.zeros(5, dtype=torch.complex64)})
    with pytest.raises(ConfigError, match="'c'"):
        write_ply(out, bad)
    clash = s.replace(attributes={"f_dc": torch.zeros(5, 1)})  # would write f_dc_0, which exists
    with pytest.raises(ConfigError, match="f_dc_0"):
        write_ply(out, clash)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["scene.ply"]


# ------------------------------------------------------------------ errors
def _valid(tmp_path, make_scene) -> bytes:
    s = make_scene(n=8, sh_degree=1)
    write_ply(tmp_path / "ok.ply", s)
    return (tmp_path / "ok.ply").read_bytes()


def test_truncated_file_names_the_byte_counts(tmp_path, make_scene):
    data = _valid(tmp_path, make_scene)
    (tmp_path / "t.ply").write_bytes(data[:-5])
    with pytest.raises(
        SceneFormatError, match=r"truncated PLY: header promises 8 vertices x 104 B = 832 B, file has 827 B"
    ):
        read_ply(tmp_path / "t.ply")


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.replace(b"end_header", b"end_hdr"), "no 'end_header'"),
        (lambda d: b"plx" + d[3:], "not a PLY file"),
        (lambda d: d.replace(b"property float x\n", b"property flot x\n"), "unknown type"),
        (
            lambda d: d.replace(b"format binary_little_endian", b"format binary_middle_endian"),
            "unsupported PLY format",
        ),
        (lambda d: d.replace(b"element vertex 8", b"element vertex eight"), "malformed PLY header line"),
        (lambda d: d.replace(b"format binary_little_endian 1.0\n", b""), "no 'format' line"),
        (lambda d: d.replace(b"ply\nformat", b"ply\nwhatever\nformat"), "unexpected line 'whatever'"),
    ],
)
def test_malformed_headers(tmp_path, make_scene, mutate, message):
    (tmp_path / "m.ply").write_bytes(mutate(_valid(tmp_path, make_scene)))
    with pytest.raises(SceneFormatError, match=message):
        read_ply(tmp_path / "m.ply")


def test_missing_fields_are_named(tmp_path, make_scene):
    data = _valid(tmp_path, make_scene)
    data = data.replace(b"property float scale_2\n", b"property float foo\n").replace(b"rot_3", b"bar_")
    (tmp_path / "m.ply").write_bytes(data)
    with pytest.raises(SceneFormatError, match=r"missing properties scale_2 rot_3$"):
        read_ply(tmp_path / "m.ply")
    bad_rest = _valid(tmp_path, make_scene).replace(b"property float f_rest_8\n", b"property float other\n")
    (tmp_path / "r.ply").write_bytes(bad_rest)
    with pytest.raises(SceneFormatError, match="8 f_rest_"):
        read_ply(tmp_path / "r.ply")


def test_compressed_ply_is_refused_clearly(tmp_path, make_scene):
    exporter = pytest.importorskip("gsplat.exporter")
    s = make_scene(n=300, sh_degree=1)
    exporter.export_splats(
        s.means, s.log_scales, s.quats, s.opacity_logits, s.sh[:, :1], s.sh[:, 1:], format="ply_compressed",
        save_to=str(tmp_path / "c.ply"),
    )  # fmt: skip
    with pytest.raises(SceneFormatError, match="compressed PLY"):
        read_ply(tmp_path / "c.ply")


def test_point_cloud_ply(tmp_path):
    n = 12
    rng = np.random.default_rng(0)
    dtype = np.dtype(
        [(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")]
        + [(c, "u1") for c in ("red", "green", "blue")]
    )
    v = np.zeros(n, dtype)
    for c in dtype.names:
        v[c] = rng.integers(0, 255, n) if c in ("red", "green", "blue") else rng.normal(size=n)
    (tmp_path / "input.ply").write_bytes(
        _header(n, [(c, "float" if dtype[c].kind == "f" else "uchar") for c in dtype.names]) + v.tobytes()
    )
    pts = read_ply_points(tmp_path / "input.ply")
    assert len(pts) == n and np.array_equal(pts.rgb[:, 2], v["blue"])
    assert np.allclose(pts.xyz[:, 0], v["x"])
    with pytest.raises(SceneFormatError, match="missing properties"):
        read_ply(tmp_path / "input.ply")
