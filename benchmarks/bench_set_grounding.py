"""Multi-target and absent-object queries through the SIMULATED grounder, per view (2D only, no 3D).

For every set query of a synthetic scene (``queries.json``: every instance of a category, look-alike
pairs, "the X and the Y", absent objects) and every training view, ``SimulatedGrounder.ground_multi``
answers with its documented error model (docs/SIMULATED_MODELS.md). The table gives, per query type
and error rate p, what one view's answer is worth (precision / recall of the ids boxed against the
targets visible in that view; how often an absent object is answered "not found"), and a 2D preview of
a set-voting rule: an id is in the answer when it is boxed in at least ``--vote-share`` of the views
it is visible in (absent queries: "not found" when no id passes). These are numbers of an EVALUATION
TOOL reading ground truth, not of any real model.

CPU:
    python benchmarks/bench_set_grounding.py                       # generates a small scene
    python benchmarks/bench_set_grounding.py --scene bench_out/scenes/standard --p 0 0.3 0.5
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
try:
    import realm  # noqa: F401
except ImportError:  # not installed (the GPU machine): use the checkout's src/
    sys.path.insert(0, str(_HERE.parent / "src"))

import numpy as np  # noqa: E402


def scene_folder(arg: str | None, tmp: Path) -> Path:
    from realm.sim import SynthConfig, generate_scene, write_scene

    if arg:
        return Path(arg)
    synth = generate_scene(SynthConfig.preset("small", seed=0))
    return write_scene(synth, tmp / "scene", render_backend="torch", device="cpu", progress=False)


def run(
    root: Path, p: float, absent_rate: float, vote_share: float, seed: int
) -> dict[str, dict[str, float]]:
    from realm.eval import score_target_ids
    from realm.sim import SimGrounderConfig, SimulatedGrounder, SimView, load_ground_truth

    gt = load_ground_truth(root)
    if not gt.set_queries:
        raise SystemExit(f"{root}: no queries.json (scene written by an older realm.sim)")
    cfg = SimGrounderConfig(absent_answer_rate=absent_rate)
    g = SimulatedGrounder(gt.instances, gt.prompts, p=p, seed=seed, cfg=cfg, set_queries=gt.set_queries)
    views = [(n, gt.id_map(n).astype(np.int64)) for n in gt.split["train"]]
    ids_of = {i.name: i.id for i in gt.instances}
    rows: dict[str, dict[str, list[float]]] = {}
    t0, calls = time.perf_counter(), 0
    for q in gt.set_queries:
        targets = {ids_of[t] for t in q["targets"]}
        r = rows.setdefault(q["type"], {k: [] for k in ("prec", "rec", "absent", "error", "vp", "vr", "nf")})
        boxed: dict[int, int] = {}
        seen: dict[int, int] = {}
        for name, ids in views:
            m = g.ground_multi(None, q["text"], context=SimView(f"{name}", ids))
            calls += 1
            visible = {t for t in targets if m.extra["sim_target_outcomes"][t] != "not_visible"}
            answered = set(m.extra["sim_answer_ids"]) if m.error is None else set()
            r["error"].append(float(m.error is not None))
            for i in answered | visible:
                boxed[i] = boxed.get(i, 0) + (i in answered)
            shown, px = np.unique(ids, return_counts=True)  # visible as the grounder counts it
            for i in shown[px >= max(cfg.min_visible_px, cfg.min_visible_share * ids.size)].tolist():
                seen[i] = seen.get(i, 0) + 1
            if visible:
                s = score_target_ids(answered, visible)
                r["prec"].append(s.precision)
                r["rec"].append(s.recall)
            if not targets:
                r["absent"].append(float(m.absent))
        voted = {i for i, n in boxed.items() if n >= vote_share * max(seen.get(i, 0), 1) and n > 0}
        s = score_target_ids(voted, targets)
        if targets:
            r["vp"].append(s.precision)
            r["vr"].append(s.recall)
        else:
            r["nf"].append(float(not voted))
    dt = (time.perf_counter() - t0) / max(calls, 1)
    out = {t: {k: float(np.mean(v)) if v else float("nan") for k, v in r.items()} for t, r in rows.items()}
    for t in out:
        out[t]["n"] = float(sum(q["type"] == t for q in gt.set_queries))
        out[t]["ms_per_call"] = 1000 * dt
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", help="synthetic scene folder (default: generate the small preset, seed 0)")
    ap.add_argument("--p", type=float, nargs="+", default=[0.0, 0.3])
    ap.add_argument("--absent-answer-rate", type=float, default=0.1)
    ap.add_argument("--vote-share", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = scene_folder(a.scene, Path(tmp))
        print(f"scene {root.name}; absent_answer_rate {a.absent_answer_rate}; vote share {a.vote_share}")
        print(
            "| p | type | queries | view precision | view recall | view 'not found' | malformed | "
            "voted precision | voted recall | voted 'not found' | ms/call |"
        )
        print("| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")

        def f(v: float) -> str:
            return "-" if np.isnan(v) else f"{100 * v:.1f}"

        for p in a.p:
            for t, r in run(root, p, a.absent_answer_rate, a.vote_share, a.seed).items():
                print(
                    f"| {p:g} | {t} | {int(r['n'])} | {f(r['prec'])} | {f(r['rec'])} | {f(r['absent'])} | "
                    f"{f(r['error'])} | {f(r['vp'])} | {f(r['vr'])} | {f(r['nf'])} | {r['ms_per_call']:.2f} |"
                )


if __name__ == "__main__":
    main()
