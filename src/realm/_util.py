"""Small shared helpers: devices, seeds, config limits, atomic writes, whole output sets.

Writing a command's outputs
---------------------------
A command that writes several files into one ``--out`` folder writes them inside :func:`output_set`::

    with output_set(out, command="realm train") as tmp:
        write_ply(tmp / "point_cloud.ply", scene)
        write_json_atomic(tmp / "train.json", record)

The files go into a fresh staging folder beside ``out`` (``.<name>.new-*``); when the block ends without
an exception a manifest (:data:`OUTPUT_MANIFEST`, listing every file) is written last and the staging
folder replaces ``out`` by two renames. So a re-run never leaves files of an earlier run, and an
interrupted or failing run leaves the earlier complete set (or nothing): never a mix. A non-empty
``out`` without a manifest (a folder realm did not write, e.g. ``--out .``) is refused, not replaced.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from realm.errors import ConfigError, DeviceError


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """``"auto"``/None -> CUDA if available else CPU; anything else is parsed and checked."""
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"device {device!r} requested but CUDA is not available on this machine")
    return dev


def rng(seed: int) -> np.random.Generator:
    """The one way realm makes a numpy random generator: always from an explicit seed."""
    return np.random.default_rng(int(seed))


_LIMITS = "realm.limits"
"""Key of a :func:`bounded` field's limits in its dataclass field metadata."""


def bounded(
    default: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """A config dataclass field defaulting to ``default`` whose value must be ``>= ge``, ``> gt``, ``<= le``
    and ``< lt`` (the limits given); the dataclass's ``__post_init__`` checks them with :func:`check_bounds`."""
    return dataclasses.field(default=default, metadata={_LIMITS: (ge, gt, le, lt)})


def check_bounds(cfg: Any) -> None:
    """Raise :class:`ConfigError` naming the first field of the dataclass ``cfg`` (in field order) whose
    value is outside its :func:`bounded` limits; NaN is outside every limit."""
    for f in dataclasses.fields(cfg):
        limits = f.metadata.get(_LIMITS)
        if limits is None:
            continue
        v = getattr(cfg, f.name)
        ge, gt, le, lt = limits
        if not (
            (ge is None or v >= ge)
            and (gt is None or v > gt)
            and (le is None or v <= le)
            and (lt is None or v < lt)
        ):
            raise ConfigError(f"{type(cfg).__name__}.{f.name}={v!r}: must be {_limits_text(ge, gt, le, lt)}")


def _limits_text(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> str:
    """``in [0, 1)``, ``>= 1``, ``> 0``, ... for the limits of :func:`bounded`."""
    low = f"[{ge:g}" if ge is not None else f"({gt:g}" if gt is not None else ""
    high = f"{le:g}]" if le is not None else f"{lt:g})" if lt is not None else ""
    if low and high:
        return f"in {low}, {high}"
    if low:
        return f">= {ge:g}" if ge is not None else f"> {gt:g}"
    return f"<= {le:g}" if le is not None else f"< {lt:g}"


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``, else delete it.

    Nothing half-written is ever left at ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp", dir=path.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~umask())  # mkstemp makes 0600; outputs get the umask's normal mode
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def umask() -> int:
    """The process's file-mode creation mask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, +-Inf) replaced by None, so that the JSON written is standard."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.generic, np.ndarray, torch.Tensor, Path)):
        return json_safe(_json_default(obj))
    return obj


def json_dumps(obj: Any, **kw: Any) -> str:
    """Standard JSON text of ``obj`` (numpy/torch/Path values converted, NaN/Inf written as null)."""
    return json.dumps(json_safe(obj), allow_nan=False, default=_json_default, **kw)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_bytes_atomic(path, (json_dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, torch.Tensor):
        return o.detach().cpu().tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_npy_atomic(path: str | Path, array: np.ndarray) -> None:
    with atomic_path(path, suffix=".npy") as tmp:
        np.save(tmp, array)


OUTPUT_MANIFEST = ".realm-output.json"
"""Written last into every output set: the command and the files of the set."""


@contextlib.contextmanager
def output_set(
    out_dir: str | Path, *, command: str = "realm", replaces: Iterable[str] = ()
) -> Iterator[Path]:
    """Yield a staging folder to write a command's whole output set into; on success it replaces
    ``out_dir`` (see the module notes), on any exception (Ctrl-C included) it is deleted and ``out_dir``
    is left as it was.

    Raises :class:`ConfigError` when ``out_dir`` is a file, or a non-empty folder without
    :data:`OUTPUT_MANIFEST` (realm never replaces a folder it did not write) unless every entry in it
    is one of the file names ``replaces`` (the set an earlier realm wrote before manifests existed).
    """
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if out.is_symlink():
            raise ConfigError(f"output folder {out} is a symbolic link; pass the folder it points to")
        if not out.is_dir():
            raise ConfigError(f"output folder {out} exists and is not a folder")
        if not (out / OUTPUT_MANIFEST).is_file() and not {p.name for p in out.iterdir()} <= set(replaces):
            raise ConfigError(
                f"output folder {out} holds files realm did not write (no {OUTPUT_MANIFEST}); "
                "choose a new or empty folder"
            )
    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=parent))
    os.chmod(stage, 0o777 & ~umask())
    old: Path | None = None
    try:
        yield stage
        files = sorted(p.relative_to(stage).as_posix() for p in stage.rglob("*") if p.is_file())
        write_json_atomic(
            stage / OUTPUT_MANIFEST,
            {"command": command, "written_unix_s": round(time.time(), 3), "files": files},
        )
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            os.replace(out, old / out.name)
        os.replace(stage, out)
    except BaseException:
        if old is not None and not out.exists() and (old / out.name).exists():
            os.replace(old / out.name, out)  # interrupted between the two renames: put the old set back
        shutil.rmtree(stage, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


_CONTROL_CHARS = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def escape_control(text: str) -> str:
    """``text`` with control characters (terminal escape sequences, NULs; not tab/newline) written as
    ``\\xNN``, so that file names or server text cannot drive the terminal."""
    return _CONTROL_CHARS.sub(lambda m: f"\\x{ord(m.group(0)):02x}", text)


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()
