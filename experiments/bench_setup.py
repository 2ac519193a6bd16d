"""A run's wall-clock with its programs compiled side by side before Stage I, against compiled
one at a time at their first calls (`train.compile_workers`).

Each run is a fresh ``python -m iil_jax.train`` process with no persistent compilation cache
(`--no-compile-cache`) and an empty Warp kernel cache of its own, so every program and every
Warp kernel compiles, as on a fresh machine. Per run it reports the process wall-clock, the
setup time (from launch to the end of the first online epoch, the first one that runs no new
program) and the `time/` fields of the compile row and of Stage I.
The runs of one call alternate between the worker counts, repeat by repeat, so that a drift of
the machine's load falls on both.

    python experiments/bench_setup.py --workers 0,2 --out setup_cpu.json      # default config
    python experiments/bench_setup.py --config configs/qc_fql.yaml --workers 0,4,8 \\
        --set env.impl=warp train.online_steps=100000 --out setup_gpu.json   # GPU scale
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import _train_process


def run(config: str, workers: int, runs: Path, sets: list[str]) -> dict:
    """One training process with `workers` compile threads: its wall-clock and time rows."""
    args = ["--config", config, "--no-compile-cache", "--set",
            f"train.compile_workers={workers}", *sets]  # fmt: skip
    kernels = tempfile.mkdtemp(dir=runs)  # Warp's kernels compile at their first launch
    rows, wall = _train_process.train(args, runs, env={"WARP_CACHE_PATH": kernels})
    times = {}  # the first seed's
    for row in rows:
        if row["stage"] in ("compile", "demos", "bc", "after_bc", "final") and not times.get(
            row["stage"]
        ):
            times[row["stage"]] = {k: round(v, 2) for k, v in row.items() if k.startswith("time/")}
    online = [r for r in rows if r["stage"] == "online"]
    setup = online[0]["time/elapsed_s"] if online else float("nan")
    return {"workers": workers, "wall_s": round(wall, 2), "setup_s": round(setup, 2),
            "times": times}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/default.yaml")
    p.add_argument("--workers", default="0,2", help="compile threads per run, comma-separated")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--set", nargs="*", default=[], help="config overrides of every run")
    p.add_argument("--out", default="")
    args = p.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for w in workers:
                row = {"repeat": repeat, **run(args.config, w, Path(tmp), args.set)}
                print(json.dumps(row), flush=True)
                results.append(row)
    first = [r for r in results if r["workers"] == workers[0]]
    base = sum(r["wall_s"] for r in first) / len(first)
    summary = {}
    for w in workers:
        mine = [r for r in results if r["workers"] == w]
        wall = sum(r["wall_s"] for r in mine) / len(mine)
        setup = sum(r["setup_s"] for r in mine) / len(mine)
        summary[str(w)] = {"wall_s": round(wall, 2), "setup_s": round(setup, 2),
                           "ratio_to_first": round(wall / base, 3)}  # fmt: skip
    result = {**_train_process.header(args), "summary": summary, "runs": results}
    print(json.dumps(summary, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
