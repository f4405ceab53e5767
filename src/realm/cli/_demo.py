"""``realm demo``: the whole pipeline on the built-in synthetic scene, end to end, on any machine.

1. render a capture of a procedural synthetic scene (``realm synth``) and train a 3DGS scene from its
images and cameras (``realm train``, CPU, small), 2. build the trained scene's identity field from SIMULATED
masks, 3. ground an explicit and an implicit query with the SIMULATED grounder/segmenter (evaluation
tools that read ground truth and err at rate p), 4. edit the scene with the results (remove, recolour),
5. write pictures and a summary page ``OUT/README.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Literal


def demo(
    *,
    out: Path = Path("demo_out"),
    preset: Literal["small", "default"] = "small",
    objects: int = 8,
    seed: int = 0,
    p: float = 0.3,
    train_steps: int = 500,
    train_data_factor: int = 2,
    device: str = "auto",
    backend: str = "auto",
) -> int:
    """Run the realm pipeline on a synthetic scene and write pictures + a summary to OUT.

    Args:
        out: output folder.
        preset: synthetic scene preset ('small' runs in minutes on 2 CPU cores).
        objects: number of queryable objects in the scene.
        seed: seed of the scene, the masks and the simulated models.
        p: error rate of the simulated grounder (share of answers naming a wrong object).
        train_steps: 3DGS training steps on the synthetic capture.
        train_data_factor: the 3DGS trains on the capture's images downscaled by this factor.
        device: 'auto', 'cpu' or 'cuda'.
        backend: renderer backend: 'auto', 'torch' or 'gsplat'.
    """
    import torch
    from rich.console import Console

    from realm.agent import Agent, QueryConfig
    from realm.agent._output import write_query_outputs
    from realm.edit import recolour, remove, write_edit
    from realm.field._build import build_field
    from realm.sim import (
        SynthConfig,
        generate_scene,
        read_ground_truth,
        trained_track_config,
        write_scene,
        write_trained_track,
    )

    con = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    capture_dir, scene_dir = out / "capture", out / "scene"
    cfg = SynthConfig.preset(preset, seed=seed, num_objects=objects)
    t0 = time.perf_counter()
    marker = capture_dir / "synth.json"
    if marker.is_file() and json.loads(marker.read_text()).get("config", {}).get("seed") == seed:
        con.print(f"[1/4] synthetic capture: reusing {capture_dir}")
    else:
        con.print(f"[1/4] synthetic capture: {preset} preset, {objects} objects, seed {seed}")
        write_scene(generate_scene(cfg), capture_dir, device=device, render_backend=backend, overwrite=True)
    timings["synth"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    done = scene_dir / "train.json"
    if done.is_file() and json.loads(done.read_text()).get("steps") == train_steps:
        con.print(f"      3DGS: reusing {scene_dir}")
    else:
        tcfg = trained_track_config(train_steps, data_factor=train_data_factor, seed=seed)
        con.print(f"      3DGS trained from the capture's images: {train_steps} steps (realm train)")
        report = write_trained_track(
            capture_dir, scene_dir, tcfg, device=device, overwrite=True, progress=True
        )
        con.print(
            f"      {report['num_gaussians']} Gaussians, held-out PSNR {report['psnr']:.2f} dB, "
            f"SSIM {report['ssim']:.3f}"
        )
    timings["train"] = time.perf_counter() - t0

    con.print("[2/4] identity field from SIMULATED masks (evaluation tool, see docs/SIMULATED_MODELS.md)")
    t0 = time.perf_counter()
    build_field(
        scene_dir,
        f"sim:seed={seed}",
        out / "field",
        device=device,
        backend=backend,
        log=lambda s: con.print("      " + s),
    )
    timings["field"] = time.perf_counter() - t0

    con.print(f"[3/4] queries with the SIMULATED grounder (p={p}) and segmenter")
    s = Agent(
        scene_dir,
        out / "field",
        grounder=f"sim:p={p},seed={seed}",
        segmenter="sim",
        cfg=QueryConfig(seed=seed),
        device=device,
        backend=backend,
    )
    prompts = json.loads((scene_dir / "prompts.json").read_text())
    names = sorted(prompts)
    picks = [(names[0], "explicit"), (names[len(names) // 2], "implicit")]
    results = []
    for k, (obj, kind) in enumerate(picks, start=1):
        q = prompts[obj][kind][0]
        t0 = time.perf_counter()
        r = s.query(q)
        timings[f"query_{k}"] = time.perf_counter() - t0
        write_query_outputs(
            s.engine,
            r,
            out / f"query_{k}",
            extra={
                "object": obj,
                "kind": kind,
                "models": {"grounder": s.grounder.name, "segmenter": s.segmenter.name, "simulated": True},
            },
        )
        gt = read_ground_truth(scene_dir).gaussian_ids
        inst = next(
            (i for i in json.loads((scene_dir / "instances.json").read_text()) if i["name"] == obj), None
        )
        iou = None
        if inst is not None:
            want = gt == inst["id"]
            iou = float((want & r.mask3d).sum() / max(1, (want | r.mask3d).sum()))
        results.append((obj, kind, q, r, iou))
        iou_s = f", 3D IoU vs ground truth {iou:.3f}" if iou is not None else ""
        con.print(f"      {kind}: {q!r} -> id {r.target_id}, {int(r.mask3d.sum())} Gaussians{iou_s}")

    con.print("[4/4] edits: remove the first object, recolour the second ('make it gold')")
    scene = s.engine.scene
    train = s.engine.cameras
    edits = []
    if results[0][3].found:
        res = remove(scene, torch.as_tensor(results[0][3].mask3d, device=scene.device))
        write_edit(res, out / "edit_remove", original=scene, cameras=train, views=3)
        edits.append(("remove", results[0][0], "edit_remove"))
    if results[1][3].found:
        res = recolour(scene, torch.as_tensor(results[1][3].mask3d, device=scene.device), "make it gold")
        write_edit(res, out / "edit_style", original=scene, cameras=train, views=3)
        edits.append(("style: make it gold", results[1][0], "edit_style"))
    timings["total"] = time.perf_counter() - t_all

    lines = [
        "# realm demo",
        "",
        f"Synthetic scene `{preset}` (seed {seed}, {objects} objects), trained as 3DGS from its rendered "
        f"capture ({train_steps} steps, `scene/train.json`).",
        "All 2D models here are SIMULATED evaluation tools that read the synthetic ground truth and err "
        f"at a documented rate (grounder p = {p}); no real MLLM or SAM was used.",
        "",
        "![capture](capture/images/"
        + sorted(p_.name for p_ in (capture_dir / "images").glob("*.png"))[0]
        + ")",
        "",
        "![trained scene: render | photo on held-out views](scene/test_views.png)",
        "",
    ]
    fq = json.loads((out / "field" / "field.json").read_text()).get("provenance", {}).get("quality")
    if fq:
        lines += [
            f"Identity field: held-out best-match IoU {fq['best_match_iou_mean']:.3f}"
            + (f", label purity {fq['label_purity']:.3f}" if "label_purity" in fq else ""),
            "",
        ]
    for k, (obj, kind, q, r, iou) in enumerate(results, start=1):
        lines += [
            f'## Query {k} ({kind}): "{q}"',
            "",
            f"Target object `{obj}`; chosen id {r.target_id}; votes {r.votes}; "
            f"{int(r.mask3d.sum())} Gaussians"
            + (f"; 3D IoU vs ground truth {iou:.3f}" if iou is not None else ""),
            "",
        ]
        if (out / f"query_{k}" / "overlays.png").is_file():
            lines += [f"![query {k}](query_{k}/overlays.png)", ""]
    for what, obj, folder in edits:
        lines += [f"## Edit: {what} (`{obj}`)", "", f"![{what}]({folder}/before_after.png)", ""]
    lines += ["## Timings (s)", "", "| stage | s |", "|---|---|"] + [
        f"| {k} | {v:.1f} |" for k, v in timings.items()
    ]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    con.print(f"done in {timings['total']:.0f} s: see {out / 'README.md'}")
    con.print(
        f"explore it in a browser: realm view {scene_dir} --field {out / 'field'} --mllm sim:p={p},seed={seed} "
        f"--out {out / 'view'}"
    )
    return 0
