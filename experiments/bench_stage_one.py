"""Stage I's time in a run that follows another method's, against a first run (compile cache).

Stage I's demonstrations are a program of their own (`training.loop.compile_phases`): it
depends on the env, the installer and the demo count, not on the method, so in a sweep of
methods (Table 2) every run after the first finds it in the persistent compilation cache. This
script measures that, each run a fresh ``python -m iil_jax.train`` process with Stage I and
behaviour cloning only (no Stage II/III):

    cold    `--second` alone, with an empty cache
    warm    `--first`, then `--second`, sharing one empty cache

and reports `time/demos_s` (Stage I's demonstrations and state, compilation included) and the
process wall-clock of `--second` in both (default: the full method, then HIL-SERL, at the
small CPU size of configs/default.yaml).

    python experiments/bench_stage_one.py --out stage_one.json                 # CPU, small
    python experiments/bench_stage_one.py --first configs/qc_fql.yaml --set env.impl=warp \\
        --out stage_one_gpu.json                                      # GPU scale
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import _train_process

# compile_workers=0: each program compiles (or loads from the cache) inside its phase
STAGE_ONE_ONLY = ("train.online_steps=0", "train.warmup_steps=0", "train.bc_steps=10",
                  "train.compile_workers=0")  # fmt: skip
# configs/default.yaml's size, for any method's config: what Stage I's program depends on
CPU_SIZE = ("env.num_envs=4", "env.horizon=150", "train.num_demos=4", "train.eval_episodes=4",
            "train.buffer_capacity=20000")  # fmt: skip


def run(config: str, cache: Path, runs: Path, sets: list[str]) -> dict:
    """One Stage-I-only training process; its Stage I time and wall-clock."""
    args = ["--config", config, "--set", *STAGE_ONE_ONLY, *sets]
    rows, wall = _train_process.train(args, runs, {"JAX_COMPILATION_CACHE_DIR": str(cache)})
    demos = next(r for r in rows if r["stage"] == "demos")
    return {"config": config, "demos_s": demos["time/demos_s"], "wall_s": wall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--first", default="configs/default.yaml", help="the first run's config")
    p.add_argument("--second", default="configs/hil_serl.yaml", help="the second run's config")
    p.add_argument("--set", nargs="*", default=list(CPU_SIZE), help="overrides of both runs "
                   "(default: the small CPU size of configs/default.yaml)")  # fmt: skip
    p.add_argument("--out", default="")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in ("cold", "warm", "runs"):
            (tmp / name).mkdir()
        cold = run(args.second, tmp / "cold", tmp / "runs", args.set)
        first = run(args.first, tmp / "warm", tmp / "runs", args.set)
        warm = run(args.second, tmp / "warm", tmp / "runs", args.set)
    result = {
        **_train_process.header(args),
        "cold": cold,
        "first": first,
        "warm": warm,
        "demos_s_saved": cold["demos_s"] - warm["demos_s"],
    }
    print(json.dumps(result, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
