"""Compare the per-query records of two benchmark outputs, timings aside (the behaviour check of a
refactor): ``realm bench accuracy`` folders (OUT/runs/<scene>/<run>.json) or ``bench_sets.py --json``
files. Prints one line per differing query and a summary; exit status 1 when any record differs.

    python benchmarks/compare_records.py BEFORE_DIR AFTER_DIR
    python benchmarks/compare_records.py before_sets.json after_sets.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

TIMING_KEYS = {"timings", "timing_means_s", "wall_s", "s_per_query", "prepare_s", "queries_s"}


def _strip(x: Any) -> Any:
    """``x`` without timing fields (seconds of any kind)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in TIMING_KEYS}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _records(path: Path) -> dict[str, Any]:
    """Query key -> record (timings aside)."""
    out: dict[str, Any] = {}
    if path.is_dir():
        for f in sorted((path / "runs").rglob("*.json")):
            run = f"{f.parent.name}/{f.stem}"
            res = json.loads(f.read_text())["result"]
            for i, q in enumerate(res["queries"]):
                out[f"{run}#{i} {q['query']}"] = _strip(q)
            out[f"{run} summary"] = _strip({k: v for k, v in res.items() if k not in ("queries", "objects")})
            out[f"{run} objects"] = _strip(res["objects"])
        return out
    doc = json.loads(path.read_text())
    for scene in doc["scenes"]:
        for i, r in enumerate(scene["records"]):
            out[f"{scene['scene']}#{i} p={r.get('p', '')} {r['query']}"] = _strip(r)
    for name, table in doc["tables"].items():
        out[f"table {name}"] = _strip(table)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    a = ap.parse_args(argv)
    before, after = _records(a.before), _records(a.after)
    keys = sorted(set(before) | set(after))
    diff = [k for k in keys if before.get(k) != after.get(k)]
    for k in diff:
        b, c = before.get(k), after.get(k)
        if isinstance(b, dict) and isinstance(c, dict):
            fields = sorted(f for f in set(b) | set(c) if b.get(f) != c.get(f))
            print(f"DIFF {k}: {', '.join(f'{f}: {b.get(f)!r} -> {c.get(f)!r}' for f in fields)}")
        else:
            print(
                f"DIFF {k}: {'missing before' if b is None else 'missing after' if c is None else 'changed'}"
            )
    print(f"{len(keys) - len(diff)} of {len(keys)} records identical (timings aside); {len(diff)} differ")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
