"""Are two runs the same? Their `metrics.jsonl` and `final_eval.json`, compared value by value
apart from the wall-clock and memory columns (`time/`, `system/`), which differ run to run.

    python experiments/compare_runs.py RUN_A RUN_B [--rtol 0]

Exact by default (a restructuring that claims unchanged behaviour must give the same numbers);
`--rtol` allows a relative tolerance on floats (e.g. across machines). Prints each differing
value and a one-line verdict; exit status 1 if they differ.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

CLOCKS = ("time/", "system/")


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith(CLOCKS)}


def _same(a, b, rtol: float) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= rtol * max(abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y, rtol) for x, y in zip(a, b, strict=True))
    return a == b


def compare(run_a: Path, run_b: Path, rtol: float = 0.0) -> list[str]:
    """The differences between two run directories, one line each (empty: the same)."""
    diffs = []
    rows = []
    for run in (run_a, run_b):
        lines = (run / "metrics.jsonl").read_text().splitlines()
        rows.append([_strip(json.loads(line)) for line in lines])
    if len(rows[0]) != len(rows[1]):
        return [f"metrics.jsonl: {len(rows[0])} rows against {len(rows[1])}"]
    for i, (a, b) in enumerate(zip(*rows, strict=True)):
        where = f"metrics.jsonl row {i} ({a.get('stage')}, step {a.get('step')})"
        if a.keys() != b.keys():
            diffs.append(f"{where}: keys differ: {sorted(a.keys() ^ b.keys())}")
            continue
        diffs += [f"{where}: {k} {a[k]!r} != {b[k]!r}" for k in a if not _same(a[k], b[k], rtol)]
    finals = []
    for run in (run_a, run_b):
        final = _strip(json.loads((run / "final_eval.json").read_text()))
        final["per_seed"] = [_strip(s) for s in final.get("per_seed", [])]
        finals.append(final)
    for k in sorted(finals[0].keys() | finals[1].keys()):
        if not _same(finals[0].get(k), finals[1].get(k), rtol):
            diffs.append(f"final_eval.json: {k} differs")
    return diffs


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--rtol", type=float, default=0.0, help="relative tolerance on floats")
    args = p.parse_args()
    diffs = compare(args.run_a, args.run_b, args.rtol)
    for line in diffs:
        print(line)
    n = len((args.run_a / "metrics.jsonl").read_text().splitlines())
    verdict = "differ" if diffs else "are the same"
    print(f"{args.run_a} and {args.run_b} {verdict} ({n} rows, wall-clock columns left out)")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
