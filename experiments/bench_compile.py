"""Compile time against run time of one env control step under XLA compiler flags (CPU).

On a CPU, compiling the MJX programs dominates a small training run. This script measures, in a
fresh process per flag set (XLA reads XLA_FLAGS once, at start-up), the time to lower and compile
a jitted scan of `BatchEnv.step` (OSC + 50 MJX substeps + observation + auto-reset) and the
median time of one call afterwards, so that a cheaper-to-compile setting can be judged by what it
costs at run time.

Example:
  python experiments/bench_compile.py --batch 4 --control-steps 4 --out bench_compile.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# iil_jax turns XLA:CPU's fusion emitters off unless XLA_FLAGS chooses (iil_jax/__init__.py), so
# each set names that flag explicitly; "fusion_emitters" is XLA's own default
FLAG_SETS = {
    "default": "--xla_cpu_use_fusion_emitters=false",
    "fusion_emitters": "--xla_cpu_use_fusion_emitters=true",
    "O0": "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0",
    "no_expensive_llvm": "--xla_cpu_use_fusion_emitters=false "
    "--xla_llvm_disable_expensive_passes=true",
}


def child(batch: int, control_steps: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv

    env = WindowInsertionEnv(EnvConfig(num_envs=batch))
    benv = BatchEnv(env)
    state = jax.jit(benv.reset)(jax.random.key(0))
    actions = np.zeros((control_steps, batch, 7), np.float32)
    actions[..., 0], actions[..., 6] = 0.4, 1.0

    def run(state, actions):
        state, _ = jax.lax.scan(lambda s, a: (benv.step(s, a), s.reward), state, actions)
        return state

    t = time.perf_counter()
    compiled = jax.jit(run).lower(state, actions).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(state, actions))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(state, actions))
        times.append(time.perf_counter() - t)
    qpos = np.asarray(out.data.qpos)
    return {
        "compile_s": compile_s,
        "run_s": float(np.median(times)),
        "control_steps_per_s": batch * control_steps / float(np.median(times)),
        "finite": bool(np.isfinite(qpos).all()),
        "qpos_sum": float(qpos.sum()),  # the flags must not change the physics (beyond rounding)
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--flags", default=",".join(FLAG_SETS), help="comma list of flag-set names")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--control-steps", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.batch, args.control_steps, args.repeats)))
        return
    names = args.flags.split(",")
    if unknown := [n for n in names if n not in FLAG_SETS]:
        p.error(f"--flags: unknown {unknown}; known: {', '.join(FLAG_SETS)}")
    rows = []
    for name in names:
        env = {**os.environ, "XLA_FLAGS": FLAG_SETS[name], "JAX_PLATFORMS": "cpu"}
        cmd = [sys.executable, __file__, "--child", "--batch", str(args.batch)]
        cmd += ["--control-steps", str(args.control_steps), "--repeats", str(args.repeats)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if out.returncode:
            raise SystemExit(f"flag set {name!r} failed:\n{out.stderr}")
        row = {
            "flags": name,
            "XLA_FLAGS": FLAG_SETS[name],
            **json.loads(out.stdout.splitlines()[-1]),
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {"batch": args.batch, "control_steps": args.control_steps, "rows": rows},
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
