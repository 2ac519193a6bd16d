"""A `python -m iil_jax.train` process as the benchmarks run it: fresh, in a run directory of
its own, its metrics rows read back (`bench_setup.py`, `bench_stage_one.py`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def train(
    args: list[str], runs: Path, env: dict[str, str] | None = None
) -> tuple[list[dict], float]:
    """Runs ``python -m iil_jax.train ARGS --set train.run_dir=...`` (`args` ends in the run's
    `--set` overrides) under `runs`; returns its metrics rows and its wall-clock (s)."""
    out = runs / str(len(list(runs.iterdir())))
    cmd = [sys.executable, "-m", "iil_jax.train", *args, f"train.run_dir={out}"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, **(env or {})})  # fmt: skip
    wall = time.perf_counter() - t0
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    (metrics,) = out.glob("*/metrics.jsonl")
    return [json.loads(line) for line in metrics.read_text().splitlines() if line], wall


def header(args) -> dict:
    """What every result file starts with: the device, the JAX version and the arguments."""
    import jax

    return {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "args": vars(args)}
