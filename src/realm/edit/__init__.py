"""Language-driven 3D editing of a grounded object: removal, replacement, style transfer.

A target is a boolean per-Gaussian mask (N,) -- loaded from ``mask3d.npy`` or produced by a query.
Every edit returns an :class:`EditResult`; Gaussians outside the target are kept bit-identical and in
their original order (new Gaussians are appended).

* :func:`remove` -- delete the target (optionally with the strays inside its hull).
* :func:`replace` -- put an asset where the target was, fitted to its gravity-aligned oriented box.
* :func:`color_transfer`, :func:`recolour` -- change only the target's SH colours, from a reference
  image's CIELAB statistics or from text ("make it gold", "paint it matte blue").
* :func:`optimize_style` -- fit only the target's SH with Adam to 2D-edited renders
  (pluggable :class:`ImageEditor`, classical default :class:`ClassicalImageEditor`).
* :func:`write_edit` -- edited PLY + before/after PNG + ``edit.json``, atomically.
"""

from realm.edit._appearance import (
    BuiltinRecolourParser,
    ColorTransferConfig,
    MLLMRecolourParser,
    RecolourConfig,
    RecolourParser,
    RecolourSpec,
    color_transfer,
    make_recolour_parser,
    recolour,
)
from realm.edit._color import lab_to_srgb, srgb_to_lab
from realm.edit._geometry import OrientedBox, oriented_box, rotate_sh
from realm.edit._optimize import (
    ClassicalEditorConfig,
    ClassicalImageEditor,
    ImageEditor,
    StyleOptConfig,
    optimize_style,
)
from realm.edit._remove import CleanupConfig, remove, stray_mask
from realm.edit._replace import ReplaceConfig, asset_from_mask, load_asset, replace
from realm.edit._result import EditResult
from realm.edit._target import Target, instance_mask, load_mask, resolve_target, validate_mask
from realm.edit._write import EditOutputs, write_edit

__all__ = [
    "BuiltinRecolourParser",
    "ClassicalEditorConfig",
    "ClassicalImageEditor",
    "CleanupConfig",
    "ColorTransferConfig",
    "EditOutputs",
    "EditResult",
    "ImageEditor",
    "MLLMRecolourParser",
    "OrientedBox",
    "RecolourConfig",
    "RecolourParser",
    "RecolourSpec",
    "ReplaceConfig",
    "StyleOptConfig",
    "Target",
    "asset_from_mask",
    "color_transfer",
    "instance_mask",
    "lab_to_srgb",
    "load_asset",
    "load_mask",
    "make_recolour_parser",
    "optimize_style",
    "oriented_box",
    "recolour",
    "remove",
    "replace",
    "resolve_target",
    "rotate_sh",
    "srgb_to_lab",
    "stray_mask",
    "validate_mask",
    "write_edit",
]
