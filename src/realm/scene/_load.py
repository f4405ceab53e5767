"""One entry point for a scene path: find the Gaussians, the cameras and the images, and load them.

A scene path is one of

* a folder holding a 3DGS PLY (``point_cloud.ply``, ``splat.ply``, the only 3DGS ``*.ply``, or an INRIA
  output tree ``point_cloud/iteration_<N>/point_cloud.ply``) beside its cameras (COLMAP ``sparse/0`` or
  ``sparse``, ``transforms.json``, or INRIA ``cameras.json``) and usually ``images/``;
* a capture folder with cameras and images but no PLY yet (``gaussians`` is None);
* a ``.ply`` file (cameras are looked for beside it, and at the root of an INRIA output tree);
* a cameras file (``transforms.json``, INRIA ``cameras.json``, or a COLMAP ``cameras.bin``/``.txt``).
"""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from realm._limits import check_cameras, image_size
from realm.errors import SceneFormatError
from realm.scene._cameras import Cameras
from realm.scene._colmap import colmap_model_kind, read_colmap
from realm.scene._gaussians import GaussianScene
from realm.scene._inria import (
    find_iteration_ply,
    iteration_output_root,
    read_inria_cameras,
    source_images_dir,
)
from realm.scene._ply import _missing_gaussian_fields, read_ply, read_ply_header, read_ply_points
from realm.scene._points import PointCloud
from realm.scene._transforms import read_json, read_transforms_json

_PLY_NAMES = ("point_cloud.ply", "splat.ply")
"""PLY file names taken as the scene's Gaussians without looking further."""
_COLMAP_DIRS = ("sparse/0", "sparse", "colmap/sparse/0")
"""Folders (relative to the scene root) searched for a COLMAP model, in order."""
_RESOLUTION_SLACK_PX = 1.0
"""Image vs. camera size: a rescale is accepted as uniform when each side is off by at most this."""


@dataclass(frozen=True)
class LoadedScene:
    """What a scene path holds."""

    gaussians: GaussianScene | None
    """The 3DGS model, or None for a capture without one."""
    cameras: Cameras
    """All cameras (empty only when loaded with ``require_cameras=False`` and none were found)."""
    root: Path
    """The scene folder."""
    format: str
    """``3dgs-ply+colmap``, ``3dgs-ply+transforms.json``, ``3dgs-ply+cameras.json``, ``inria-output``,
    ``colmap``, ``transforms.json``, ``cameras.json`` or ``3dgs-ply`` (no cameras)."""
    ply_path: Path | None
    cameras_path: Path | None
    """The cameras source: COLMAP model folder, ``transforms.json`` or ``cameras.json``."""
    images_dir: Path | None
    """The images folder used to resolve ``cameras.image_paths`` (None when unknown)."""
    points: PointCloud | None = None
    """Sparse SfM points when the source has them (COLMAP points3D, ``ply_file_path``, INRIA input.ply)."""
    notes: tuple[str, ...] = ()
    """Human-readable notes on what the loader did (e.g. cameras rescaled to the images' size)."""


# ----------------------------------------------------------------------------------------------- finding
_GAUSSIAN_ONLY = ("opacity", "scale_0", "rot_0", "f_dc_0")
"""Properties only a 3DGS PLY has: a PLY with some of them but not all the 3DGS fields is a broken 3DGS
PLY (an error), not a point cloud to pass over."""


def _gaussian_candidate(path: Path, *, reserved: bool) -> bool:
    """Whether the PLY ``path`` is the scene's 3DGS PLY. A PLY whose header is broken, or a ``reserved``
    name (point_cloud.ply, splat.ply) or a PLY with 3DGS-only properties that lacks required ones, raises
    :class:`SceneFormatError` naming its problem; a valid non-3DGS PLY (a point cloud) is False."""
    el = read_ply_header(path).element("vertex")
    names = [n for n, _ in el.properties] if el is not None else []
    missing = _missing_gaussian_fields(names)
    if not missing:
        return True
    if reserved or any(n in names for n in _GAUSSIAN_ONLY):
        what = f"missing properties {' '.join(missing)}" if el is not None else "no 'vertex' element"
        raise SceneFormatError(path, f"not a 3DGS PLY: {what}")
    return False


def find_gaussian_ply(folder: str | Path) -> Path | None:
    """The 3DGS PLY of a scene folder (see the module notes), or None. Several candidates -> error; a
    PLY there that is broken raises :class:`SceneFormatError` (it is never taken as absent)."""
    folder = Path(folder)
    for name in _PLY_NAMES:
        if (folder / name).is_file() and _gaussian_candidate(folder / name, reserved=True):
            return folder / name
    tree = find_iteration_ply(folder)
    if tree is not None:
        return tree
    plys = sorted(p for p in folder.glob("*.ply") if p.is_file() and _gaussian_candidate(p, reserved=False))
    if len(plys) > 1:
        names = ", ".join(p.name for p in plys)
        raise SceneFormatError(folder, f"several 3DGS PLY files ({names}); pass the one to load")
    return plys[0] if plys else None


def find_cameras(folder: str | Path, *, prefer_inria: bool = False) -> tuple[str, Path] | None:
    """``(kind, path)`` of the cameras in ``folder`` -- kind ``colmap`` (model folder), ``transforms.json``
    or ``cameras.json`` -- or None. COLMAP is preferred, INRIA ``cameras.json`` first with ``prefer_inria``."""
    folder = Path(folder)
    found: list[tuple[str, Path]] = []
    colmap = next((folder / d for d in _COLMAP_DIRS if colmap_model_kind(folder / d)), None)
    if colmap is not None:
        found.append(("colmap", colmap))
    if (folder / "transforms.json").is_file():
        found.append(("transforms.json", folder / "transforms.json"))
    if (folder / "cameras.json").is_file():
        found.insert(0 if prefer_inria else len(found), ("cameras.json", folder / "cameras.json"))
    return found[0] if found else None


def _cameras_of_file(path: Path) -> tuple[str, Path] | None:
    if path.name.startswith(("cameras.", "images.", "points3D.")) and path.suffix in (".bin", ".txt"):
        return ("colmap", path.parent) if colmap_model_kind(path.parent) else None
    if path.suffix == ".json":
        head = read_json(path)
        return ("cameras.json", path) if isinstance(head, list) else ("transforms.json", path)
    return None


# ----------------------------------------------------------------------------------------------- images
def missing_images(cameras: Cameras) -> list[int]:
    """Indices of the cameras whose image file is unknown (None) or does not exist."""
    return [i for i, p in enumerate(cameras.image_paths) if p is None or not Path(p).is_file()]


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image's header; a broken or oversized image is an error."""
    return image_size(path)


def match_image_sizes(cameras: Cameras) -> tuple[Cameras, list[str]]:
    """Rescale cameras to the size of their image files where those differ (e.g. ``images_4``).

    Cameras are grouped by size; the first existing image of each group is probed (header only). A
    non-uniform rescale (aspect ratio changed by more than a pixel) raises :class:`SceneFormatError`.
    Returns the cameras and one note per rescaled group.
    """
    sizes = np.stack([cameras.width, cameras.height], axis=1)
    out = {k: getattr(cameras, k).copy() for k in ("fx", "fy", "cx", "cy", "width", "height")}
    notes = []
    for w, h in np.unique(sizes, axis=0):
        idx = np.flatnonzero((sizes[:, 0] == w) & (sizes[:, 1] == h))
        probe = next(
            (
                cameras.image_paths[i]
                for i in idx
                if cameras.image_paths[i] is not None and Path(cameras.image_paths[i]).is_file()
            ),
            None,
        )
        size = _image_size(Path(probe)) if probe is not None else None
        if size is None or size == (w, h):
            continue
        iw, ih = size
        if abs(w * ih / h - iw) > _RESOLUTION_SLACK_PX and abs(h * iw / w - ih) > _RESOLUTION_SLACK_PX:
            raise SceneFormatError(
                probe, f"image is {iw}x{ih} but its camera is {w}x{h} (not a uniform rescale)"
            )
        sub = cameras[idx].resized_to(iw, ih)
        for k in out:
            out[k][idx] = getattr(sub, k)
        notes.append(f"{len(idx)} cameras rescaled from {w}x{h} to the images' {iw}x{ih}")
    if not notes:
        return cameras, notes
    rescaled = Cameras(
        world_to_cam=cameras.world_to_cam,
        distortion=cameras.distortion,
        image_paths=cameras.image_paths,
        names=cameras.names,
        **out,
    )
    return rescaled, notes


def _colmap_root(model_dir: Path) -> Path:
    """The scene folder of a COLMAP model folder (``<root>/sparse/0`` or ``<root>/sparse``)."""
    if model_dir.name == "sparse":
        return model_dir.parent
    if model_dir.parent.name == "sparse":
        return model_dir.parent.parent
    return model_dir


def _resolve_images(root: Path, images: str | Path | None) -> Path | None:
    if images is None:
        return None
    p = Path(images)
    if not p.is_absolute() and not p.exists():
        p = root / p
    if not p.is_dir():
        raise SceneFormatError(p, "images folder does not exist")
    return p


def _common_dir(paths: list[Path | None]) -> Path | None:
    parents = {Path(p).parent for p in paths if p is not None}
    return parents.pop() if len(parents) == 1 else None


# ----------------------------------------------------------------------------------------------- loading
_MALFORMED = (
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    OverflowError,
    ZeroDivisionError,
    UnicodeDecodeError,
    np.linalg.LinAlgError,
    struct.error,
)
"""Exceptions a reader meets on malformed values (ragged arrays, strings for numbers, ...); at the loader's
boundary they become one-line :class:`SceneFormatError`s naming the file."""


@contextlib.contextmanager
def _malformed_is_format_error(path: Path, what: str) -> Iterator[None]:
    try:
        yield
    except _MALFORMED as e:
        detail = " ".join(str(e).split())[:160] or type(e).__name__
        raise SceneFormatError(path, f"malformed {what}: {detail}") from None


def _read_cameras(
    kind: str, path: Path, root: Path, images_dir: Path | None
) -> tuple[Cameras, Path | None, PointCloud | None]:
    with _malformed_is_format_error(path, f"{kind} cameras"):
        cams, images_dir, points = _read_cameras_unchecked(kind, path, root, images_dir)
    check_cameras(path, cams)
    return cams, images_dir, points


def _read_cameras_unchecked(
    kind: str, path: Path, root: Path, images_dir: Path | None
) -> tuple[Cameras, Path | None, PointCloud | None]:
    if kind == "colmap":
        model = read_colmap(path)
        if images_dir is None:
            images_dir = root / "images"
        return model.to_cameras(images_dir), images_dir, model.points
    if kind == "transforms.json":
        cams, top = read_transforms_json(path, images_dir=images_dir)
        points = None
        if isinstance(top.get("ply_file_path"), str) and (path.parent / top["ply_file_path"]).is_file():
            points = read_ply_points(path.parent / top["ply_file_path"])
        return cams, images_dir or _common_dir(cams.image_paths), points
    if images_dir is None:
        images_dir = source_images_dir(path.parent)
    if images_dir is None and (root / "images").is_dir():
        images_dir = root / "images"
    return read_inria_cameras(path, images_dir=images_dir), images_dir, None


def load_scene(
    path: str | Path,
    *,
    images: str | Path | None = None,
    cameras: str | Path | None = None,
    check_images: bool = False,
    match_images: bool = True,
    require_cameras: bool = True,
) -> LoadedScene:
    """Load what the scene path ``path`` holds (see the module notes).

    Args:
        path: a scene folder, a ``.ply`` file, or a cameras file.
        images: the images folder (absolute, or relative to the scene folder, e.g. ``"images_4"``); default
            ``images/`` for COLMAP, the frames' own paths for ``transforms.json``, ``cfg_args``' source for
            an INRIA output.
        cameras: a cameras source to use instead of searching (COLMAP model folder or cameras file).
        check_images: raise :class:`SceneFormatError` if any image referenced by the cameras is missing.
        match_images: rescale cameras whose images have another resolution (see :func:`match_image_sizes`).
        require_cameras: raise when no cameras are found (else ``cameras`` is empty).
    """
    path = Path(path)
    if not path.exists():
        raise SceneFormatError(path, "no such file or folder")
    ply: Path | None = None
    source: tuple[str, Path] | None = None
    if path.is_file():
        if path.suffix.lower() == ".ply":
            ply = path
            root = iteration_output_root(path) or path.parent
        else:
            source = _cameras_of_file(path)
            if source is None:
                raise SceneFormatError(
                    path, "not a scene file (expected .ply, transforms.json, cameras.json or COLMAP)"
                )
            root = _colmap_root(source[1]) if source[0] == "colmap" else path.parent
    else:
        root = path
        ply = find_gaussian_ply(root)
    inria_tree = ply is not None and iteration_output_root(ply) is not None
    if cameras is not None:
        cpath = Path(cameras)
        source = ("colmap", cpath) if cpath.is_dir() else _cameras_of_file(cpath)
        if source is None or (source[0] == "colmap" and not colmap_model_kind(source[1])):
            raise SceneFormatError(cpath, "not a cameras source (COLMAP model folder or cameras file)")
    if source is None:
        source = find_cameras(root, prefer_inria=inria_tree)
    images_dir = _resolve_images(root, images)
    notes: list[str] = []
    points = None
    if source is None:
        if require_cameras:
            raise SceneFormatError(
                root, "no cameras found (looked for sparse/0, sparse, transforms.json, cameras.json)"
            )
        cams = Cameras(world_to_cam=np.zeros((0, 4, 4)), fx=[], fy=[], cx=[], cy=[], width=[], height=[])
    else:
        cams, images_dir, points = _read_cameras(source[0], source[1], root, images_dir)
        if match_images and len(cams):
            cams, notes = match_image_sizes(cams)
    if inria_tree and points is None and (root / "input.ply").is_file():
        points = read_ply_points(root / "input.ply")
    if check_images and len(cams):
        gone = missing_images(cams)
        if gone:
            shown = ", ".join(cams.names[i] for i in gone[:3])
            where = images_dir if images_dir is not None else root
            raise SceneFormatError(
                where, f"{len(gone)} of {len(cams)} images the cameras reference are missing ({shown}, ...)"
            )
    if images_dir is not None and not images_dir.is_dir():
        images_dir = None
    kind = source[0] if source is not None else None
    if inria_tree:
        fmt = "inria-output"
    elif ply is not None:
        fmt = f"3dgs-ply+{kind}" if kind else "3dgs-ply"
    else:
        fmt = kind
    gaussians = None
    if ply is not None:
        with _malformed_is_format_error(ply, "PLY"):
            gaussians = read_ply(ply)
        dropped = int(gaussians.meta.get("dropped_invalid", 0))
        if dropped:
            notes.append(
                f"dropped {dropped} Gaussians with non-finite values or zero rotations from {ply.name}"
            )
    if gaussians is not None and source is not None and not len(cams) and require_cameras:
        raise SceneFormatError(source[1], "holds no cameras")
    return LoadedScene(
        gaussians=gaussians,
        cameras=cams,
        root=root,
        format=fmt,
        ply_path=ply,
        cameras_path=source[1] if source is not None else None,
        images_dir=images_dir,
        points=points,
        notes=tuple(notes),
    )
