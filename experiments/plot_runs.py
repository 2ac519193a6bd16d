"""Training runs side by side: held-out success against wall-clock and env steps, the first
evaluation at or above a target, and where each run's time went (from its `time/` keys).

    python experiments/plot_runs.py scratch=RUN_DIR pretrained=RUN_DIR --target 0.9 \\
        --out results/pixels_h100.png

Each argument is ``LABEL=PATH``, PATH a run directory or its ``metrics.jsonl``. Writes the
figure to ``--out`` and the numbers beside it (``.json``), and prints both tables.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def read(path: str) -> list[dict]:
    p = Path(path)
    p = p / "metrics.jsonl" if p.is_dir() else p
    if not p.is_file():
        raise SystemExit(f"{path}: no metrics.jsonl")
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def evaluations(rows: list[dict]) -> list[dict]:
    """Every held-out evaluation: minutes since launch, env steps, success and its interval."""
    return [
        {
            "stage": r["stage"],
            "minutes": r["time/elapsed_s"] / 60,
            "env_steps": r.get("step", 0),
            "success": r["eval/success_rate"],
            "ci": [r["eval/success_ci_low"], r["eval/success_ci_high"]],
            "episodes": r.get("eval/episodes"),
        }
        for r in rows
        if "eval/success_rate" in r
    ]


def breakdown(rows: list[dict]) -> dict[str, float]:
    """Seconds per part of the run; ``steady_*`` are medians over online epochs after the first."""
    total = lambda key, stages: sum(r.get(key, 0.0) for r in rows if r["stage"] in stages)
    online = [r for r in rows if r["stage"] == "online" and "time/collect_s" in r]
    parts = {
        # tracing overlaps compilation since 2026-12-24 (`time/trace_and_compile_s`); before,
        # it came first (`time/lower_s`, then `time/compile_s`)
        "compile": total("time/trace_and_compile_s", {"compile"})
        or total("time/lower_s", {"compile"}) + total("time/compile_s", {"compile"}),
        "stage I demonstrations": total("time/demos_s", {"demos"}),
        "stage I BC": total("time/bc_s", {"bc"}),
        "evaluations": sum(r.get("time/eval_s", 0.0) for r in rows),
        "warm-up epochs": total("time/collect_s", {"warmup"}) + total("time/update_s", {"warmup"}),
        "online collection": total("time/collect_s", {"online"}),
        "online updates": total("time/update_s", {"online"}),
    }
    elapsed = max(r["time/elapsed_s"] for r in rows)
    parts["other (logging, checkpoints, host)"] = elapsed - sum(parts.values())
    parts["total"] = elapsed
    if len(online) > 1:
        parts["steady_collect_s"] = statistics.median(r["time/collect_s"] for r in online[1:])
        parts["steady_update_s"] = statistics.median(r["time/update_s"] for r in online[1:])
        parts["online_epochs"] = len(online)
    return parts


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("runs", nargs="+", help="LABEL=PATH")
    p.add_argument("--target", type=float, default=0.9, help="held-out success to reach")
    p.add_argument("--out", required=True, help="figure (PNG); the numbers go beside it")
    args = p.parse_args(argv)
    runs = {}
    for spec in args.runs:
        label, sep, path = spec.partition("=")
        if not sep or not label:
            p.error(f"{spec!r}: expected LABEL=PATH")
        rows = read(path)
        evals = evaluations(rows)
        reached = next((e for e in evals if e["success"] >= args.target), None)
        runs[label] = {"evaluations": evals, "reached": reached, "time": breakdown(rows)}

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for label, run in runs.items():
        ev = run["evaluations"]
        for ax, x in zip(axes, ("minutes", "env_steps"), strict=True):
            xs = [e[x] for e in ev]
            ax.plot(xs, [e["success"] for e in ev], marker="o", label=label)
            ax.fill_between(xs, [e["ci"][0] for e in ev], [e["ci"][1] for e in ev], alpha=0.2)
    for ax, name in zip(axes, ("minutes since launch", "env steps"), strict=True):
        ax.axhline(args.target, color="grey", linestyle="--", linewidth=1)
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out success (95% interval)")
    axes[0].legend()
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    out.with_suffix(".json").write_text(json.dumps(runs, indent=1) + "\n")

    for label, run in runs.items():
        hit = run["reached"]
        when = f"{hit['minutes']:.1f} min, {hit['env_steps']:,} env steps" if hit else "never"
        print(f"{label}: {args.target:.0%} first reached at {when}")
        for e in run["evaluations"]:
            lo, hi = e["ci"]
            print(f"  {e['minutes']:6.1f} min {e['env_steps']:>9,} steps  {e['success']:6.1%}"
                  f"  ({lo:.1%}-{hi:.1%})")  # fmt: skip
    print("| part | " + " | ".join(runs) + " |")
    for k in next(iter(runs.values()))["time"]:
        print(f"| {k} | " + " | ".join(f"{r['time'].get(k, 0):.1f}" for r in runs.values()) + " |")
    return runs


if __name__ == "__main__":
    main()
