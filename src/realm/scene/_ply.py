"""3D Gaussian Splatting PLY files (the INRIA layout), read and written with numpy structured arrays.

The layout written by the original 3DGS code (via plyfile) is one ``vertex`` element of float32
properties ``x y z nx ny nz f_dc_0..2 f_rest_0..M-1 opacity scale_0..2 rot_0..3``; gsplat's exporter
writes the same without the normals; nerfstudio's splatfacto exporter writes the INRIA order, or, in its
``rgb`` colour mode, ``red green blue`` (uchar) instead of the SH coefficients. Values are stored raw:
log-scales, opacity logits, unnormalised (w, x, y, z) quaternions, SH coefficients.

``f_rest`` is channel-major: property ``f_rest_{c * (K - 1) + j}`` is coefficient ``j + 1`` of colour
channel ``c``, i.e. ``sh[:, 1 + j, c]`` of our (N, K, 3) array.

Reading keeps the normals (``attributes["normals"]``, (N, 3)) and every other property
(``attributes[name]``, (N,), its own dtype), and records the header in ``meta["ply_header"]`` so that
:func:`write_ply` reproduces a file read by :func:`read_ply` byte for byte while the scene still fits
that header (same SH degree and the same extra attributes).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from realm._limits import check_count
from realm._util import atomic_path
from realm.errors import ConfigError, SceneFormatError
from realm.scene._gaussians import SH_C0, GaussianScene, sh_degree_from_k
from realm.scene._points import PointCloud

# PLY scalar type names (both spellings) -> numpy type code without byte order.
PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_FORMATS = {"ascii": "<", "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER_BYTES = 1 << 20
"""A PLY header longer than this is taken as malformed (no ``end_header`` found)."""

_CORE_SCALARS = (
    "x",
    "y",
    "z",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
)
_DC = ("f_dc_0", "f_dc_1", "f_dc_2")
_RGB = ("red", "green", "blue")
_NORMALS = ("nx", "ny", "nz")
_F_REST = re.compile(r"f_rest_(\d+)$")


@dataclass(frozen=True)
class PlyElement:
    """One ``element`` of a PLY header."""

    name: str
    count: int
    properties: tuple[tuple[str, str], ...]
    """(property name, type as spelled in the header); type ``"list"`` for list properties."""


@dataclass(frozen=True)
class PlyHeader:
    """A parsed PLY header."""

    lines: tuple[str, ...]
    """The header lines verbatim (without line terminators), ``ply`` to ``end_header``."""
    newline: str
    """The line terminator the header uses (``"\\n"`` or ``"\\r\\n"``)."""
    format: str
    """``ascii``, ``binary_little_endian`` or ``binary_big_endian``."""
    elements: tuple[PlyElement, ...]
    data_offset: int
    """Byte offset of the first data byte."""

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)


# ----------------------------------------------------------------------------------------------- header
def read_ply_header(path: str | Path) -> PlyHeader:
    """Parse the header of the PLY file at ``path`` (reads only the header)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(_MAX_HEADER_BYTES)
    except OSError as e:
        raise SceneFormatError(path, f"cannot read PLY file: {e.strerror or e}") from e
    if not head.startswith(b"ply"):
        raise SceneFormatError(path, "not a PLY file (does not start with 'ply')")
    m = re.search(rb"\nend_header[ \t]*(\r?\n)", head)
    if m is None:
        raise SceneFormatError(path, "malformed PLY header: no 'end_header' line")
    newline = m.group(1).decode()
    try:
        text = head[: m.end()].decode("ascii")
    except UnicodeDecodeError as e:
        raise SceneFormatError(path, "malformed PLY header: not ASCII text") from e
    raw_lines = [ln.rstrip("\r") for ln in text[: -len(newline)].split("\n")]
    fmt = None
    elements: list[list[Any]] = []
    for i, line in enumerate(raw_lines):
        words = line.split()
        if i == 0:
            if words != ["ply"]:
                raise SceneFormatError(path, "malformed PLY header: first line is not 'ply'")
            continue
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format":
            if len(words) != 3:
                raise SceneFormatError(path, f"malformed PLY header line {line!r}")
            if words[1] not in _FORMATS:
                raise SceneFormatError(path, f"unsupported PLY format {words[1]!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise SceneFormatError(path, f"malformed PLY header line {line!r}")
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property":
            if not elements:
                raise SceneFormatError(path, f"malformed PLY header: {line!r} before any 'element'")
            if len(words) == 5 and words[1] == "list":
                elements[-1][2].append((words[4], "list"))
            elif len(words) == 3 and words[1] in PLY_TYPES:
                elements[-1][2].append((words[2], words[1]))
            else:
                raise SceneFormatError(path, f"malformed PLY header line {line!r} (unknown type?)")
        else:
            raise SceneFormatError(path, f"malformed PLY header: unexpected line {line!r}")
    if fmt is None:
        raise SceneFormatError(path, "malformed PLY header: no 'format' line")
    return PlyHeader(
        lines=tuple(raw_lines),
        newline=newline,
        format=fmt,
        elements=tuple(PlyElement(n, c, tuple(p)) for n, c, p in elements),
        data_offset=m.end(),
    )


def _vertex_dtype(path: Path, header: PlyHeader) -> np.dtype:
    el = header.element("vertex")
    if el is None:
        raise SceneFormatError(path, "PLY has no 'vertex' element")
    names = [p for p, _ in el.properties]
    if any(t == "list" for _, t in el.properties):
        raise SceneFormatError(path, "unsupported PLY: list properties in the 'vertex' element")
    if len(set(names)) != len(names):
        raise SceneFormatError(path, "malformed PLY header: repeated vertex property names")
    if "packed_position" in names or header.element("chunk") is not None:
        raise SceneFormatError(
            path, "compressed PLY (packed_* / chunk element) is not supported; decompress it"
        )
    for e in header.elements:
        if e.name != "vertex" and e.count > 0:
            raise SceneFormatError(path, f"unsupported PLY: element {e.name!r} ({e.count}) besides 'vertex'")
    order = _FORMATS[header.format]
    return np.dtype([(n, order + PLY_TYPES[t]) for n, t in el.properties])


def read_ply_vertices(path: str | Path) -> tuple[PlyHeader, np.ndarray]:
    """The header and the ``vertex`` element of a PLY file as a structured array (N,)."""
    path = Path(path)
    header = read_ply_header(path)
    dtype = _vertex_dtype(path, header)
    n = header.element("vertex").count
    check_count(path, n, "vertices")
    if header.format == "ascii":
        return header, _read_ascii(path, header, dtype, n)
    need = n * dtype.itemsize
    have = path.stat().st_size - header.data_offset
    if have < need:
        raise SceneFormatError(
            path,
            f"truncated PLY: header promises {n} vertices x {dtype.itemsize} B = {need} B, file has {have} B",
        )
    return header, np.fromfile(path, dtype=dtype, count=n, offset=header.data_offset)


def _read_ascii(path: Path, header: PlyHeader, dtype: np.dtype, n: int) -> np.ndarray:
    with open(path, "rb") as f:
        f.seek(header.data_offset)
        tokens = f.read().split()
    p = len(dtype.names)
    if len(tokens) < n * p:
        raise SceneFormatError(path, f"truncated PLY: {len(tokens)} values for {n} vertices x {p} properties")
    try:
        table = np.array(tokens[: n * p], dtype=np.float64).reshape(n, p)
    except ValueError as e:
        raise SceneFormatError(path, f"malformed ASCII PLY data: {e}") from e
    out = np.empty(n, dtype=dtype)
    for i, name in enumerate(dtype.names):
        col, kind = table[:, i], dtype[name]
        if kind.kind in "iu" and len(col):
            info = np.iinfo(kind)
            bad = ~np.isfinite(col) | (col != np.round(col)) | (col < info.min) | (col > info.max)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                raise SceneFormatError(
                    path, f"ASCII PLY vertex {j}: {name}={col[j]:g} does not fit its type {kind.name}"
                )
        out[name] = col
    return out


def _block_view(records: np.ndarray, keys: list[str] | tuple[str, ...]) -> np.ndarray | None:
    """(N, len(keys)) strided view of fields ``keys`` of a structured array when they are consecutive and of
    one type (the usual case: ``f_rest_0..``, ``scale_0..2``), else None. One pass over the records reads or
    writes the whole block, instead of one strided pass per field."""
    dt = records.dtype
    if not keys or not records.shape[0] or any(k not in dt.names for k in keys):
        return None
    ftype, off = dt.fields[keys[0]][:2]
    for i, k in enumerate(keys):
        if dt.fields[k][:2] != (ftype, off + i * ftype.itemsize):
            return None
    n = records.shape[0]
    return np.ndarray(
        (n, len(keys)), ftype, buffer=records, offset=off, strides=(dt.itemsize, ftype.itemsize)
    )


def _gather(records: np.ndarray, keys: list[str] | tuple[str, ...], dtype: Any = np.float32) -> np.ndarray:
    """Fields ``keys`` as a contiguous (N, len(keys)) array of ``dtype``."""
    view = _block_view(records, keys)
    if view is not None:
        return view.astype(dtype)
    out = np.empty((records.shape[0], len(keys)), dtype)
    for i, k in enumerate(keys):
        out[:, i] = records[k]
    return out


def _scatter(records: np.ndarray, keys: list[str] | tuple[str, ...], block: np.ndarray) -> None:
    """Write (N, len(keys)) ``block`` into the fields ``keys`` (those the records have)."""
    view = _block_view(records, keys)
    if view is not None:
        view[...] = block
        return
    for i, k in enumerate(keys):
        if k in records.dtype.names:
            records[k] = block[:, i]


# ----------------------------------------------------------------------------------------------- read
def _f_rest_count(path: Path, names: list[str]) -> int:
    idx = sorted(int(m.group(1)) for n in names if (m := _F_REST.match(n)))
    if idx != list(range(len(idx))):
        raise SceneFormatError(path, "f_rest_* properties are not numbered 0..M-1")
    if len(idx) % 3:
        raise SceneFormatError(path, f"{len(idx)} f_rest_* properties is not a multiple of 3")
    try:
        sh_degree_from_k(len(idx) // 3 + 1)
    except ValueError as e:
        raise SceneFormatError(path, f"{len(idx)} f_rest_* properties is no SH degree 0..3") from e
    return len(idx)


def _missing_gaussian_fields(names: list[str]) -> list[str]:
    have = set(names)
    missing = [n for n in _CORE_SCALARS if n not in have]
    if not set(_DC) <= have and not set(_RGB) <= have:
        missing += [n for n in _DC if n not in have]
    return missing


def is_gaussian_ply(path: str | Path) -> bool:
    """Whether ``path`` is a PLY whose header has the 3DGS fields (reads only the header; never raises)."""
    try:
        el = read_ply_header(path).element("vertex")
    except (SceneFormatError, OSError):
        return False
    return el is not None and not _missing_gaussian_fields([p for p, _ in el.properties])


def _layout_name(props: tuple[tuple[str, str], ...], m: int) -> str:
    names = [n for n, _ in props]
    rest = [f"f_rest_{i}" for i in range(m)]
    tail = ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    all_float = all(t in ("float", "float32") for _, t in props)
    if names == ["x", "y", "z", *_NORMALS, *_DC, *rest, *tail] and all_float:
        return "inria"
    if names == ["x", "y", "z", *_DC, *rest, *tail] and all_float:
        return "gsplat"
    if names == ["x", "y", "z", *_NORMALS, *_RGB, *rest, *tail]:
        return "nerfstudio-rgb"
    return "custom"


def read_ply(path: str | Path) -> GaussianScene:
    """Read a 3DGS PLY (binary either endianness, or ASCII) into a :class:`GaussianScene` (float32, CPU).

    Raises :class:`SceneFormatError` for a malformed or truncated file, an unsupported format, or
    missing required properties (named in the message).
    """
    path = Path(path)
    header, v = read_ply_vertices(path)
    names = list(v.dtype.names)
    missing = _missing_gaussian_fields(names)
    if missing:
        raise SceneFormatError(path, f"not a 3DGS PLY: missing properties {' '.join(missing)}")
    m = _f_rest_count(path, names)
    k = m // 3 + 1
    n = v.shape[0]

    if not v.flags.c_contiguous:
        v = np.ascontiguousarray(v)

    def cols(keys: tuple[str, ...] | list[str]) -> torch.Tensor:  # (N, len(keys)) float32
        return torch.from_numpy(_gather(v, keys))

    if set(_DC) <= set(names):
        dc = cols(_DC)
        used = {*_DC}
    else:  # nerfstudio "rgb" colour mode: uint8 colours -> DC coefficient
        dc = (cols(_RGB) / 255.0 - 0.5) / SH_C0
        used = {*_RGB}
    rest = cols([f"f_rest_{i}" for i in range(m)]).reshape(n, 3, k - 1).transpose(1, 2)
    used |= {f"f_rest_{i}" for i in range(m)} | set(_CORE_SCALARS)
    attributes: dict[str, torch.Tensor] = {}
    if set(_NORMALS) <= set(names):
        attributes["normals"] = torch.from_numpy(_gather(v, _NORMALS, v.dtype["nx"].newbyteorder("=")))
        used |= set(_NORMALS)
    for name in names:
        if name not in used:
            attributes[name] = torch.from_numpy(
                np.ascontiguousarray(v[name]).astype(v.dtype[name].newbyteorder("="))
            )
    props = header.element("vertex").properties
    scene = GaussianScene(
        means=cols(["x", "y", "z"]),
        quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        log_scales=cols(["scale_0", "scale_1", "scale_2"]),
        opacity_logits=cols(["opacity"])[:, 0].contiguous(),
        sh=torch.cat([dc[:, None], rest], dim=1).contiguous(),
        attributes=attributes,
        meta={
            "source_format": "3dgs-ply",
            "source_path": str(path),
            "ply_layout": _layout_name(props, m),
            "ply_header": {
                "lines": list(header.lines),
                "newline": header.newline,
                "format": header.format,
                "properties": [list(p) for p in props],
            },
        },
    )
    return drop_invalid(scene)


def invalid_gaussians(scene: GaussianScene) -> torch.Tensor:
    """(N,) bool: Gaussians with a non-finite mean, scale, rotation, opacity or SH coefficient, or a
    zero-length rotation quaternion."""
    bad = ~torch.isfinite(scene.means).all(1) | ~torch.isfinite(scene.log_scales).all(1)
    bad |= ~torch.isfinite(scene.quats).all(1) | ~(scene.quats.abs().sum(1) > 0)
    bad |= ~torch.isfinite(scene.opacity_logits) | ~torch.isfinite(scene.sh).flatten(1).all(1)
    return bad


def drop_invalid(scene: GaussianScene) -> GaussianScene:
    """``scene`` without its :func:`invalid_gaussians`; how many were dropped is ``meta["dropped_invalid"]``
    (0 when none; a scene with none dropped is returned as it is)."""
    bad = invalid_gaussians(scene)
    count = int(bad.sum())
    if count:
        scene = scene.subset(~bad)
    scene.meta["dropped_invalid"] = count
    return scene


def read_ply_points(path: str | Path) -> PointCloud:
    """Read a point-cloud PLY (``x y z`` and optionally ``red green blue``), e.g. INRIA's ``input.ply``
    or nerfstudio's ``sparse_pc.ply``."""
    path = Path(path)
    _, v = read_ply_vertices(path)
    names = set(v.dtype.names)
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise SceneFormatError(path, f"not a point cloud PLY: missing properties {' '.join(missing)}")
    xyz = np.stack([v[c].astype(np.float64) for c in ("x", "y", "z")], axis=1).reshape(-1, 3)
    if set(_RGB) <= names:
        rgb = np.stack([v[c] for c in _RGB], axis=1).astype(np.uint8)
    else:
        rgb = np.full((len(xyz), 3), 128, np.uint8)
    return PointCloud(xyz=xyz, rgb=rgb)


# ----------------------------------------------------------------------------------------------- write
_TORCH_TO_PLY = {
    torch.float32: "float",
    torch.float64: "double",
    torch.float16: "float",
    torch.bfloat16: "float",
    torch.int8: "char",
    torch.uint8: "uchar",
    torch.bool: "uchar",
    torch.int16: "short",
    torch.uint16: "ushort",
    torch.int32: "int",
    torch.uint32: "uint",
}


def _default_properties(k: int, layout: str) -> list[tuple[str, str]]:
    props = [("x", "float"), ("y", "float"), ("z", "float")]
    if layout == "inria":
        props += [(c, "float") for c in _NORMALS]
    props += [(c, "float") for c in _DC]
    props += [(f"f_rest_{i}", "float") for i in range(3 * (k - 1))]
    props += [("opacity", "float"), *[(f"scale_{i}", "float") for i in range(3)]]
    props += [(f"rot_{i}", "float") for i in range(4)]
    return props


def _attribute_type(name: str, value: torch.Tensor) -> str:
    if value.dtype in _TORCH_TO_PLY:
        return _TORCH_TO_PLY[value.dtype]
    if value.dtype == torch.int64:
        if value.numel() == 0 or (value.min() >= -(2**31) and value.max() < 2**31):
            return "int"
        return "double"
    raise ConfigError(f"attribute {name!r} has dtype {value.dtype}, which a PLY file cannot hold")


def _fits_header(scene: GaussianScene, props: list[tuple[str, str]]) -> bool:
    """Whether every property of a recorded header can be filled from ``scene``."""
    names = [n for n, _ in props]
    m = sum(1 for n in names if _F_REST.match(n))
    if m != 3 * (scene.sh.shape[1] - 1) or _missing_gaussian_fields(names):
        return False
    n = scene.num_gaussians
    for name in names:
        if name in _CORE_SCALARS or name in _DC or name in _NORMALS or _F_REST.match(name):
            continue
        if name in _RGB and not set(_DC) <= set(names):
            continue
        a = scene.attributes.get(name)
        if a is None or tuple(a.shape) != (n,):
            return False
    return True


def _blocks(
    scene: GaussianScene, names: set[str], extra: dict[str, np.ndarray]
) -> list[tuple[list[str], np.ndarray]]:
    """(property names, (N, len) values) blocks covering every PLY property in ``names``."""
    n, k = scene.num_gaussians, scene.sh.shape[1]
    normals = scene.attributes.get("normals")
    rest = scene.sh[:, 1:].transpose(1, 2).reshape(n, 3 * (k - 1))  # column c*(K-1)+j is sh[:, 1+j, c]
    blocks = [
        (["x", "y", "z"], _np(scene.means)),
        (list(_DC), _np(scene.sh[:, 0])),
        ([f"f_rest_{i}" for i in range(3 * (k - 1))], _np(rest)),
        (["opacity"], _np(scene.opacity_logits)[:, None]),
        (["scale_0", "scale_1", "scale_2"], _np(scene.log_scales)),
        (["rot_0", "rot_1", "rot_2", "rot_3"], _np(scene.quats)),
    ]
    if normals is not None or not any(c in scene.attributes for c in _NORMALS):  # else nx.. are 1-D extras
        blocks.append((list(_NORMALS), _np(normals) if normals is not None else np.zeros((n, 3), np.float32)))
    if not set(_DC) <= names:  # nerfstudio "rgb" mode: colours from the DC coefficient
        rgb = (0.5 + SH_C0 * _np(scene.sh[:, 0]).astype(np.float64)) * 255.0
        blocks.append((list(_RGB), np.clip(np.round(rgb), 0, 255)))
    covered = {c for keys, _ in blocks for c in keys}
    blocks += [([c], values[:, None]) for c, values in extra.items()]
    blocks += [([c], _np(scene.attributes[c])[:, None]) for c in names if c not in covered and c not in extra]
    return blocks


def _np(t: torch.Tensor) -> np.ndarray:
    t = t.detach().cpu()
    if t.dtype in (torch.float16, torch.bfloat16):
        t = t.float()
    return t.numpy()


def _header_bytes(lines: list[str], newline: str) -> bytes:
    return (newline.join(lines) + newline).encode("ascii")


def write_ply(
    path: str | Path, scene: GaussianScene, *, layout: Literal["auto", "inria", "gsplat"] = "auto"
) -> None:
    """Write ``scene`` as a binary 3DGS PLY, atomically.

    Args:
        path: output file.
        scene: the Gaussians (any device).
        layout: ``"auto"`` reuses the header the scene was read with (``meta["ply_header"]``) when the
            scene still fits it -- so read -> write reproduces the file byte for byte -- and otherwise
            writes the INRIA layout; ``"inria"`` is the original 3DGS layout (with normals, zeros when
            the scene has none); ``"gsplat"`` is gsplat's exporter layout (no normals).

    Attributes not in the layout are appended as extra properties: (N,) as ``name``, (N, D, ...) as
    ``name_0 .. name_{D-1}`` (flattened), with the PLY type of their dtype (int64 as ``int`` when it fits).
    """
    n = scene.num_gaussians
    recorded = scene.meta.get("ply_header") if layout == "auto" else None
    if recorded is not None and _fits_header(scene, [tuple(p) for p in recorded["properties"]]):
        props = [(p[0], p[1]) for p in recorded["properties"]]
        lines, newline, fmt = list(recorded["lines"]), recorded["newline"], recorded["format"]
        if fmt == "ascii":
            fmt = "binary_little_endian"
            lines = [f"format {fmt} 1.0" if ln.split()[:1] == ["format"] else ln for ln in lines]
        for i, ln in enumerate(lines):
            w = ln.split()
            if w[:2] == ["element", "vertex"] and int(w[2]) != n:
                lines[i] = f"element vertex {n}"
    else:
        props = _default_properties(scene.sh.shape[1], "gsplat" if layout == "gsplat" else "inria")
        lines, newline, fmt = None, "\n", "binary_little_endian"
    names = {p for p, _ in props}
    extra: dict[str, np.ndarray] = {}
    for name, value in scene.attributes.items():
        if name == "normals" and (layout == "gsplat" or set(_NORMALS) <= names):
            continue
        if name in names:
            continue
        if name == "normals":
            cols = list(_NORMALS)
        else:
            cols = (
                [name] if value.ndim == 1 else [f"{name}_{i}" for i in range(int(np.prod(value.shape[1:])))]
            )
        clash = [c for c in cols if c in names]
        if clash:
            raise ConfigError(f"attribute {name!r} would write PLY properties {clash} that already exist")
        typ = _attribute_type(name, value)
        flat = _np(value.reshape(n, int(np.prod(value.shape[1:]))))
        for i, c in enumerate(cols):
            props.append((c, typ))
            names.add(c)
            extra[c] = flat[:, i]
    if lines is None:
        lines = ["ply", f"format {fmt} 1.0", f"element vertex {n}", *[f"property {t} {p}" for p, t in props]]
        lines.append("end_header")
    else:  # recorded header: insert appended properties after the last vertex property line
        last = next(i for i, ln in enumerate(lines) if ln.split()[:2] == ["element", "vertex"])
        for i in range(last + 1, len(lines)):
            word = lines[i].split()[:1]
            if word in (["element"], ["end_header"]):
                break
            if word == ["property"]:
                last = i
        n_recorded = len(recorded["properties"])
        lines[last + 1 : last + 1] = [f"property {t} {p}" for p, t in props[n_recorded:]]
    order = _FORMATS[fmt]
    dtype = np.dtype([(p, order + PLY_TYPES[t]) for p, t in props])
    data = np.empty(n, dtype)
    for keys, block in _blocks(scene, names, extra):
        _scatter(data, keys, block)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(_header_bytes(lines, newline))
        data.tofile(f)
