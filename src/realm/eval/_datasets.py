"""Readers of 2D-mask segmentation benchmarks into one :class:`SegDataset`.

Layouts (a *view* is an image's file name without extension, e.g. ``frame_00053``):

LERF-Mask (Gaussian Grouping's release; also our synthetic scenes)::

    images/<view>.jpg            every image
    images_train/<view>.jpg      the train split = the names present here
    sparse/0/...                 COLMAP model (cameras), read by ``realm.scene.load_scene``
    test_mask/<view>/<object>.png  binary ground truth per test view and object
    split.json                   optional {"train": [...], "test": [...]}; wins over images_train/
    prompts.json                 optional prompt file (``realm.eval.read_prompts`` formats)

  Without ``split.json`` the test views are the folders of ``test_mask/``.

3D-OVS::

    images/<view>.jpg            every image; row i of poses_bounds.npy is the i-th name in sorted order
    poses_bounds.npy             LLFF (N, 17) poses + near/far bounds (see :func:`cameras_from_llff`)
    segmentations/classes.txt    class names, one per line
    segmentations/<view>/<class>.png  binary ground truth; these views are the test views

  A segmentation folder names its view by the image's stem, or (as 3D-OVS's own loader reads it,
  ``int(folder)``) by the index of the image in sorted order; in the released data both agree. The
  train views are the other images (``train_includes_test=True`` trains on all, as 3D-OVS's loader did).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from realm.errors import SceneFormatError
from realm.eval._metrics import binarize, read_mask
from realm.eval._prompts import Query, QueryKind, default_prompts, read_prompts
from realm.scene import Cameras

Layout = Literal["lerf_mask", "3dovs"]
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
"""File name endings (case-insensitive) counted as images."""
PROMPT_FILE_NAMES = ("prompts.json", "object_dict.json")
"""Prompt files looked for in a dataset root, in this order, when none is given."""


@dataclass
class SegDataset:
    """One scene of a 2D-mask segmentation benchmark.

    Attributes:
        root: the scene folder.
        layout: "lerf_mask" or "3dovs".
        scene_path: the path to give ``realm.scene.load_scene`` (the scene folder).
        image_paths: view -> image file, every view, in sorted file-name order.
        train_views, test_views: view names, in ``image_paths`` order.
        objects: ground-truth object (class) names.
        gt_masks: (view, object) -> ground-truth mask PNG, for every annotated pair.
        prompts: object -> queries (explicit first); every object has at least one.
        prompt_file: the prompt file read, or None (object names used as queries).
        cameras: one OpenCV camera per view in ``image_paths`` order where the layout stores them
            outside COLMAP (3D-OVS); None for LERF-Mask (see :meth:`load_cameras`).
        near_far: (V, 2) per-view depth bounds from ``poses_bounds.npy`` (3D-OVS) or None.
    """

    root: Path
    layout: Layout
    scene_path: Path
    image_paths: dict[str, Path]
    train_views: list[str]
    test_views: list[str]
    objects: list[str]
    gt_masks: dict[tuple[str, str], Path]
    prompts: dict[str, list[Query]]
    prompt_file: Path | None = None
    cameras: Cameras | None = None
    near_far: np.ndarray | None = field(default=None, repr=False)

    @property
    def views(self) -> list[str]:
        """Every view name, in sorted image order."""
        return list(self.image_paths)

    def gt_mask(self, view: str, obj: str) -> np.ndarray:
        """(H, W) bool ground truth of ``obj`` in ``view`` (GG binarisation: grey level > 128)."""
        try:
            path = self.gt_masks[(view, obj)]
        except KeyError:
            raise KeyError(f"no ground-truth mask for object {obj!r} in view {view!r}") from None
        return binarize(read_mask(path))

    def objects_in(self, view: str) -> list[str]:
        """The objects annotated in ``view``, in ``objects`` order."""
        return [o for o in self.objects if (view, o) in self.gt_masks]

    def queries(self, kind: QueryKind | None = None) -> list[tuple[str, Query]]:
        """(object, query) pairs, optionally of one kind only, in ``objects`` order."""
        return [(o, q) for o in self.objects for q in self.prompts[o] if kind is None or q.kind == kind]

    def view_indices(self, views: list[str]) -> list[int]:
        """Positions of ``views`` in :attr:`views` (e.g. to index :meth:`load_cameras`)."""
        pos = {v: i for i, v in enumerate(self.image_paths)}
        missing = [v for v in views if v not in pos]
        if missing:
            raise SceneFormatError(self.root, f"views {missing} are not among the images")
        return [pos[v] for v in views]

    def load_cameras(self) -> Cameras:
        """One camera per view, in :attr:`views` order.

        3D-OVS: the cameras from ``poses_bounds.npy``. LERF-Mask: the cameras of
        ``realm.scene.load_scene(scene_path)``, matched to the views by image file stem.
        """
        if self.cameras is not None:
            return self.cameras
        from realm.scene import load_scene  # imported when needed: masks alone need no scene reader

        loaded = load_scene(self.scene_path)
        cams = loaded if isinstance(loaded, Cameras) else getattr(loaded, "cameras", None)
        if not isinstance(cams, Cameras):
            raise SceneFormatError(self.scene_path, "the scene reader returned no cameras")
        by_stem: dict[str, int] = {}
        for i, name in enumerate(cams.names):
            by_stem.setdefault(Path(name).stem, i)
        missing = [v for v in self.image_paths if v not in by_stem]
        if missing:
            raise SceneFormatError(
                self.scene_path, f"no camera for views {missing[:5]} ({len(missing)} in all)"
            )
        return cams[[by_stem[v] for v in self.image_paths]]


# ------------------------------------------------------------------------------------------- helpers
def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise SceneFormatError(path, f"missing folder ({what})")
    return path


def _list_images(folder: Path) -> dict[str, Path]:
    """stem -> image path of the images directly in ``folder``, sorted by file name."""
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir(), key=lambda p: p.name):
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES:
            if p.stem in out:
                raise SceneFormatError(p, f"two images share the view name {p.stem!r} ({out[p.stem].name})")
            out[p.stem] = p
    return out


def _check_png(path: Path) -> None:
    """Raise a one-line SceneFormatError unless ``path`` is a readable image (header and chunk CRCs)."""
    try:
        with Image.open(path) as im:
            im.verify()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise SceneFormatError(path, f"unreadable mask image ({type(e).__name__}: {e})") from None


def _mask_files(folder: Path) -> dict[str, Path]:
    """object name -> PNG of the masks in one view folder (hidden files ignored)."""
    files = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() == ".png" and not p.name.startswith(".")
    )
    for p in files:
        _check_png(p)
    return {p.stem: p for p in files}


def mask_folder(folder: str | Path) -> dict[tuple[str, str], Path]:
    """(view, object) -> PNG of a mask folder in GG's layout ``<folder>/<view>/<object>.png``.

    Used for ground truth (``test_mask/``) and for saved predictions alike, e.g.
    ``score_views(mask_folder("result/figurines"), dataset.gt_masks)``. Every PNG is checked readable.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneFormatError(folder, "missing mask folder")
    out: dict[tuple[str, str], Path] = {}
    for sub in sorted(
        (p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")), key=lambda p: p.name
    ):
        out.update({(sub.name, obj): path for obj, path in _mask_files(sub).items()})
    return out


def _resolve_view(name: str, images: dict[str, Path], where: Path) -> str:
    """A view given as stem or file name -> its stem; SceneFormatError when no such image."""
    if name in images:
        return name
    p = Path(name)
    if p.suffix.lower() in IMAGE_SUFFIXES and p.stem in images:
        return p.stem
    raise SceneFormatError(where, f"view {name!r} is not among the images in images/")


def _in_image_order(views: set[str], images: dict[str, Path]) -> list[str]:
    return [v for v in images if v in views]


def _instance_objects(root: Path) -> list[str]:
    """Queryable object names of a realm synthetic scene (``instances.json``), else []."""
    import json

    p = root / "instances.json"
    if not p.is_file():
        return []
    try:
        rows = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return []
    return [
        str(r["name"])
        for r in rows
        if isinstance(r, dict) and r.get("kind", "object") == "object" and "name" in r
    ]


def _assemble(
    root: Path,
    layout: Layout,
    images: dict[str, Path],
    train: set[str],
    test: set[str],
    objects: list[str],
    gt: dict[tuple[str, str], Path],
    prompts: str | Path | None,
    **extra: object,
) -> SegDataset:
    """The dataset, with prompts from ``prompts``, else the first prompt file found, else object names."""
    if prompts is None:
        prompts = next((root / n for n in PROMPT_FILE_NAMES if (root / n).is_file()), None)
    if prompts is None:
        prompt_map = default_prompts(objects)
    else:
        # a realm synthetic scene lists every object in instances.json; objects that no test view shows
        # have prompts but no test masks: they are known (not an error) and simply not scored
        known = list(objects) + [o for o in _instance_objects(root) if o not in objects]
        prompt_map = {o: q for o, q in read_prompts(prompts, known).items() if o in objects}
    return SegDataset(
        root=root,
        layout=layout,
        scene_path=root,
        image_paths=images,
        train_views=_in_image_order(train, images),
        test_views=_in_image_order(test, images),
        objects=objects,
        gt_masks=gt,
        prompts=prompt_map,
        prompt_file=None if prompts is None else Path(prompts),
        **extra,  # type: ignore[arg-type]
    )


# ---------------------------------------------------------------------------------------- LERF-Mask
def read_lerf_mask(root: str | Path, *, prompts: str | Path | None = None) -> SegDataset:
    """Read a scene in Gaussian Grouping's LERF-Mask layout (see module doc); ``prompts`` overrides the
    prompt file found in the scene folder."""
    root = Path(root)
    images = _list_images(_require_dir(root / "images", "every image of the scene"))
    if not images:
        raise SceneFormatError(root / "images", "no images")
    mask_root = _require_dir(root / "test_mask", "ground-truth masks test_mask/<view>/<object>.png")

    gt = {(_resolve_view(v, images, p.parent), obj): p for (v, obj), p in mask_folder(mask_root).items()}
    masked = {v for v, _ in gt}
    if not gt:
        raise SceneFormatError(mask_root, "no mask PNGs in any view folder")

    split_file = root / "split.json"
    if split_file.is_file():
        try:
            split = json.loads(split_file.read_text(encoding="utf-8"))
            train_names, test_names = list(split["train"]), list(split["test"])
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
            raise SceneFormatError(
                split_file, f'expected {{"train": [...], "test": [...]}} ({type(e).__name__}: {e})'
            ) from None
        train = {_resolve_view(str(n), images, split_file) for n in train_names}
        test = {_resolve_view(str(n), images, split_file) for n in test_names}
        stray = sorted(masked - test)
        if stray:
            raise SceneFormatError(
                mask_root, f"views {stray} have masks but are not test views in split.json"
            )
    elif (root / "images_train").is_dir():
        train = {_resolve_view(n, images, root / "images_train") for n in _list_images(root / "images_train")}
        test = masked
    else:
        raise SceneFormatError(root / "images_train", "missing folder (the train split), and no split.json")

    return _assemble(root, "lerf_mask", images, train, test, sorted({obj for _, obj in gt}), gt, prompts)


# ------------------------------------------------------------------------------------------- 3D-OVS
def cameras_from_llff(
    poses_bounds: np.ndarray,
    *,
    image_sizes: list[tuple[int, int]] | None = None,
    names: list[str] | None = None,
    image_paths: list[Path | None] | None = None,
) -> tuple[Cameras, np.ndarray]:
    """OpenCV cameras and (N, 2) near/far bounds from LLFF ``poses_bounds`` (N, 17).

    Row layout: 15 numbers = a 3x5 matrix (row-major) ``[c0 c1 c2 | t | (H, W, f)]``, then near, far.
    ``c0, c1, c2`` are the camera's *down*, *right* and *back* axes in world coordinates and ``t`` its
    centre (camera-to-world). OpenCV wants right, down, forward, so the camera-to-world rotation is
    ``[c1, c0, -c2]`` (its determinant is the same as LLFF's, +1 for a rotation). Intrinsics: ``fx = fy
    = f``, principal point at the image centre ``(W/2, H/2)``. With ``image_sizes`` ((width, height) per
    camera, e.g. of downscaled images) the intrinsics are scaled to that size (fx by width/W, fy by
    height/H, as 3D-OVS's loader does). No re-centring or re-scaling of the world.
    """
    pb = np.asarray(poses_bounds, np.float64)
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise SceneFormatError("poses_bounds.npy", f"expected shape (N, 17), got {pb.shape}")
    n = pb.shape[0]
    mats = pb[:, :15].reshape(n, 3, 5)
    down, right, back, centre = mats[:, :, 0], mats[:, :, 1], mats[:, :, 2], mats[:, :, 3]
    h, w, f = mats[:, 0, 4], mats[:, 1, 4], mats[:, 2, 4]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, down, -back, centre
    if image_sizes is None:
        width, height = w, h
    else:
        assert len(image_sizes) == n, (len(image_sizes), n)
        width = np.array([s[0] for s in image_sizes], np.float64)
        height = np.array([s[1] for s in image_sizes], np.float64)
    sx, sy = width / w, height / h
    cams = Cameras(
        world_to_cam=np.linalg.inv(c2w),
        fx=f * sx,
        fy=f * sy,
        cx=w / 2 * sx,
        cy=h / 2 * sy,
        width=np.round(width).astype(np.int64),
        height=np.round(height).astype(np.int64),
        image_paths=list(image_paths) if image_paths is not None else [],
        names=list(names) if names is not None else [],
    )
    return cams, pb[:, 15:17].copy()


def _image_size(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise SceneFormatError(path, f"unreadable image ({type(e).__name__}: {e})") from None


def read_3dovs(
    root: str | Path, *, prompts: str | Path | None = None, train_includes_test: bool = False
) -> SegDataset:
    """Read a scene in the 3D-OVS layout (see module doc); ``prompts`` overrides the prompt file found in
    the scene folder; ``train_includes_test`` puts every image in the train split."""
    root = Path(root)
    images = _list_images(_require_dir(root / "images", "every image of the scene"))
    if not images:
        raise SceneFormatError(root / "images", "no images")
    seg_root = _require_dir(root / "segmentations", "ground-truth masks segmentations/<view>/<class>.png")
    classes_file = seg_root / "classes.txt"
    if not classes_file.is_file():
        raise SceneFormatError(classes_file, "missing file (class names, one per line)")
    classes = [ln.strip() for ln in classes_file.read_text(encoding="utf-8").splitlines() if ln.strip()]
    if not classes:
        raise SceneFormatError(classes_file, "no class names")
    if len(set(classes)) != len(classes):
        raise SceneFormatError(
            classes_file, f"duplicate class names {sorted({c for c in classes if classes.count(c) > 1})}"
        )

    pb_file = root / "poses_bounds.npy"
    if not pb_file.is_file():
        raise SceneFormatError(pb_file, "missing file (LLFF poses and bounds)")
    try:
        poses_bounds = np.load(pb_file, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise SceneFormatError(pb_file, f"unreadable ({type(e).__name__}: {e})") from None
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17:
        raise SceneFormatError(pb_file, f"expected shape (N, 17), got {poses_bounds.shape}")
    if poses_bounds.shape[0] != len(images):
        raise SceneFormatError(pb_file, f"{poses_bounds.shape[0]} poses for {len(images)} images in images/")

    order = list(images)
    gt: dict[tuple[str, str], Path] = {}
    for folder in sorted((p for p in seg_root.iterdir() if p.is_dir()), key=lambda p: p.name):
        if folder.name in images:
            view = folder.name
        elif folder.name.isdigit() and int(folder.name) < len(order):
            view = order[int(folder.name)]
        else:
            raise SceneFormatError(folder, "masks of a view that is not among the images (by name or index)")
        masks = _mask_files(folder)
        unknown = sorted(set(masks) - set(classes))
        if unknown:
            raise SceneFormatError(folder, f"masks for classes {unknown} not listed in classes.txt")
        absent = [c for c in classes if c not in masks]
        if absent:
            raise SceneFormatError(folder, f"no mask for classes {absent}")
        if any(v == view for v, _ in gt):
            raise SceneFormatError(folder, f"a second mask folder for view {view!r}")
        gt.update({(view, c): masks[c] for c in classes})
    test = {v for v, _ in gt}
    if not test:
        raise SceneFormatError(seg_root, "no view folders with masks")

    cams, near_far = cameras_from_llff(
        poses_bounds,
        image_sizes=[_image_size(p) for p in images.values()],
        names=[p.name for p in images.values()],
        image_paths=list(images.values()),
    )
    train = set(images) if train_includes_test else set(images) - test
    return _assemble(
        root, "3dovs", images, train, test, classes, gt, prompts, cameras=cams, near_far=near_far
    )


def read_dataset(root: str | Path, *, prompts: str | Path | None = None) -> SegDataset:
    """Read a scene in whichever layout it has: ``test_mask/`` -> LERF-Mask, ``segmentations/`` -> 3D-OVS."""
    root = Path(root)
    if not root.is_dir():
        raise SceneFormatError(root, "dataset folder does not exist")
    if (root / "test_mask").is_dir():
        return read_lerf_mask(root, prompts=prompts)
    if (root / "segmentations").is_dir():
        return read_3dovs(root, prompts=prompts)
    raise SceneFormatError(root, "unknown layout: neither test_mask/ (LERF-Mask) nor segmentations/ (3D-OVS)")
