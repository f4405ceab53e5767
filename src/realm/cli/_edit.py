"""``realm edit remove|replace|style PATH (--query "..." --field FIELD [--mllm SPEC] | --mask mask3d.npy)
--out DIR``: edit the grounded object and write ``edited.ply``, ``before_after.png`` and ``edit.json``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from realm._util import file_sha256, resolve_device
from realm.edit import CleanupConfig, ColorTransferConfig, RecolourConfig, ReplaceConfig, StyleOptConfig
from realm.errors import ConfigError, SceneFormatError
from realm.scene import Cameras, GaussianScene


@dataclass(frozen=True)
class TargetArgs:
    """Which object to edit: exactly one of ``--mask`` or ``--query`` (with ``--field``)."""

    mask: Path | None = None
    """Saved per-Gaussian mask (N,) bool or 0/1, e.g. the mask3d.npy written by ``realm query``."""
    query: str | None = None
    """Sentence naming the object (runs the REALM query; needs --field)."""
    field: Path | None = None
    """Identity field built by ``realm field build`` (query mode)."""
    mllm: str | None = None
    """Grounder spec for the query (sim, http(s)://HOST[:PORT][/PATH][#MODEL], qwen:DIR); for style also
    parses the instruction when it is an http(s) server."""
    sam: str | None = None
    """Segmenter spec for the query: 'sim' (simulated, synthetic scenes only), 'sam:DIR' or a SAM / SAM 2
    folder (default: 'sim' with a simulated grounder)."""
    targets: Literal["one", "many", "auto"] = "one"
    """Query mode: 'one' object, or 'many' (every object the query names, e.g. "all the mugs": the edit
    applies to all of them; see ``realm query --targets``)."""


@dataclass(frozen=True)
class OutputArgs:
    """Where and how the result is written."""

    views: int = 3
    """Views (evenly spaced cameras) in the before/after picture."""
    resolution: int = 256
    """Longest side (pixels) of each before/after picture."""
    device: str = "auto"
    """Torch device for rendering/optimisation (auto, cpu, cuda, cuda:1)."""
    backend: str = "auto"
    """Render backend (auto, torch, gsplat)."""


def _load(path: Path, device: str) -> tuple[GaussianScene, Cameras, dict[str, Any]]:
    from realm.scene import load_scene

    loaded = load_scene(path)
    if loaded.gaussians is None:
        raise SceneFormatError(path, "holds no 3DGS PLY to edit")
    inputs: dict[str, Any] = {"scene_path": str(path)}
    if loaded.ply_path is not None:
        inputs["scene_ply_sha256"] = file_sha256(loaded.ply_path)
    return loaded.gaussians.to(resolve_device(device)), loaded.cameras, inputs


def _segmenter(mllm: str, sam: str | None) -> str:
    from realm.sim import segmenter_for

    return segmenter_for(mllm, sam)


def _run(path: Path, target: TargetArgs, out_args: OutputArgs, out: Path, edit_fn) -> int:
    from realm.edit import resolve_target, write_edit

    scene, cameras, inputs = _load(path, out_args.device)
    mllm = target.mllm or "sim"
    tgt = resolve_target(
        path,
        mask=target.mask,
        query=target.query,
        field=target.field,
        mllm=mllm,
        sam=_segmenter(mllm, target.sam) if target.query is not None else target.sam,
        scene=scene,
        query_options={"device": out_args.device, "backend": out_args.backend},
        targets=target.targets,
    )
    result = edit_fn(scene, tgt.mask.to(scene.device), cameras)
    result.record["inputs"].update(inputs)
    result.record["target"] = tgt.source
    outputs = write_edit(
        result,
        out,
        original=scene,
        cameras=cameras if len(cameras) else None,
        views=out_args.views,
        resolution=out_args.resolution,
        render_kw={"backend": out_args.backend},
    )
    rec = result.record
    print(
        f"{rec['operation']}: target {rec['target_count']} Gaussians, removed {rec['removed_count']}, "
        f"added {rec['added_count']}, restyled {rec['modified_count']} -> {outputs.ply}"
    )
    return 0


def remove_cmd(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    out: Path,
    target: Annotated[TargetArgs, tyro.conf.OmitArgPrefixes] = TargetArgs(),
    cleanup: bool = False,
    labels: str | None = None,
    cleanup_cfg: CleanupConfig = CleanupConfig(),
    output: Annotated[OutputArgs, tyro.conf.OmitArgPrefixes] = OutputArgs(),
) -> int:
    """Remove the target object (optionally with the stray Gaussians around it).

    Args:
        path: Scene folder or 3DGS PLY.
        out: Output folder.
        target: Which object.
        cleanup: Also remove strays inside the target's dilated convex hull.
        labels: Per-Gaussian attribute holding instance labels that protect other objects during
            clean-up (e.g. instance_id); without it only faint/tiny floaters go.
        cleanup_cfg: Clean-up thresholds.
        output: Output options.
    """
    from realm.edit import remove

    def edit(scene, mask, _cams):
        lab = None
        if labels is not None:
            if labels not in scene.attributes:
                raise ConfigError(f"--labels {labels!r} is not a per-Gaussian attribute of the scene")
            lab = scene.attributes[labels]
        return remove(scene, mask, cleanup=cleanup, cleanup_cfg=cleanup_cfg, labels=lab)

    return _run(path, target, output, out, edit)


def replace_cmd(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    out: Path,
    target: Annotated[TargetArgs, tyro.conf.OmitArgPrefixes] = TargetArgs(),
    asset: Path | None = None,
    asset_instance: int | None = None,
    asset_mask: Path | None = None,
    fit: ReplaceConfig = ReplaceConfig(),
    output: Annotated[OutputArgs, tyro.conf.OmitArgPrefixes] = OutputArgs(),
) -> int:
    """Replace the target object by an asset fitted to its oriented box.

    Args:
        path: Scene folder or 3DGS PLY.
        out: Output folder.
        target: Which object.
        asset: A 3DGS PLY to put in its place.
        asset_instance: Or another object of the same scene, by its instance_id.
        asset_mask: Or another object of the same scene, by a saved per-Gaussian mask.
        fit: How the asset is fitted.
        output: Output options.
    """
    from realm.edit import asset_from_mask, instance_mask, load_asset, load_mask, replace

    if sum(x is not None for x in (asset, asset_instance, asset_mask)) != 1:
        raise ConfigError(
            "give exactly one asset: --asset FILE.ply, --asset-instance ID or --asset-mask FILE"
        )

    def edit(scene, mask, _cams):
        if asset is not None:
            a = load_asset(asset)
            src: dict[str, Any] = {"kind": "ply", "path": str(asset), "sha256": file_sha256(asset)}
        elif asset_instance is not None:
            a = asset_from_mask(scene, instance_mask(scene, asset_instance).to(scene.device))
            src = {"kind": "instance", "instance_id": asset_instance}
        else:
            assert asset_mask is not None
            a = asset_from_mask(scene, load_mask(asset_mask, len(scene)).to(scene.device))
            src = {"kind": "mask", "path": str(asset_mask), "sha256": file_sha256(asset_mask)}
        return replace(scene, mask, a, cfg=fit, asset_source=src)

    return _run(path, target, output, out, edit)


def style_cmd(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    out: Path,
    target: Annotated[TargetArgs, tyro.conf.OmitArgPrefixes] = TargetArgs(),
    instruction: str | None = None,
    reference: Path | None = None,
    optimize: bool = False,
    transfer_cfg: ColorTransferConfig = ColorTransferConfig(),
    recolour_cfg: RecolourConfig = RecolourConfig(),
    opt_cfg: StyleOptConfig = StyleOptConfig(),
    output: Annotated[OutputArgs, tyro.conf.OmitArgPrefixes] = OutputArgs(),
) -> int:
    """Restyle only the target's appearance: recolour from text, or transfer a reference image's colours;
    with --optimize, fit the target's SH to 2D-edited renders instead.

    Args:
        path: Scene folder or 3DGS PLY.
        out: Output folder.
        target: Which object.
        instruction: Text such as "make it gold" or "paint it matte blue".
        reference: Or a reference image whose colour statistics the target takes.
        optimize: Fit the target's SH with Adam to renders edited by the classical 2D editor.
        transfer_cfg: Colour-transfer options (with --reference).
        recolour_cfg: Recolour options (with --instruction).
        opt_cfg: Optimisation options (with --optimize).
        output: Output options.
    """
    from realm.edit import ClassicalImageEditor, color_transfer, optimize_style, recolour
    from realm.edit._appearance import make_recolour_parser

    if (instruction is None) == (reference is None):
        raise ConfigError('give exactly one of --instruction "make it gold" or --reference IMAGE')
    ref = _read_image(reference) if reference is not None else None
    parser = make_recolour_parser(target.mllm) if instruction is not None else None

    def edit(scene, mask, cams):
        if optimize:
            if ref is not None:
                editor = ClassicalImageEditor(reference=ref)
            else:
                assert parser is not None and instruction is not None
                spec = parser.parse(instruction)
                if spec.rgb is None:
                    raise ConfigError(f"--optimize needs a colour; {instruction!r} names none")
                editor = ClassicalImageEditor(rgb=spec.rgb)
            if len(cams) == 0:
                raise ConfigError("--optimize needs the scene's cameras")
            res = optimize_style(
                scene, mask, cams, editor, cfg=opt_cfg, render_kw={"backend": output.backend}
            )
            if instruction is not None:
                res.record["parameters"]["instruction"] = instruction
            return res
        if ref is not None:
            return color_transfer(scene, mask, ref, cfg=transfer_cfg)
        assert instruction is not None
        res = recolour(scene, mask, instruction, parser=parser, cfg=recolour_cfg)
        _say_if_fell_back(parser)
        return res

    return _run(path, target, output, out, edit)


def _say_if_fell_back(parser) -> None:
    """Tell the user (stderr, one line) when the MLLM recolour parser failed and the builtin rules ran."""
    import sys

    from realm.models._http import clean

    why = getattr(parser, "last_error", None)
    if why:
        print(
            f"note: the MLLM recolour parser failed ({clean(why)}); used the builtin rules", file=sys.stderr
        )


def _read_image(path: Path) -> np.ndarray:
    from realm._limits import read_image

    return read_image(path, "RGB")


COMMANDS = {"remove": remove_cmd, "replace": replace_cmd, "style": style_cmd}
