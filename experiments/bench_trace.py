"""Tracing time of a run's programs, with one world's step and reset jitted once per env (today)
against traced inline at every call site (before), and what the nesting does to the physics.

`WindowInsertionEnv` jits one world's `reset`, `step` and controller terms once, so that every
program of a run (demonstrations, collection, evaluation, init) reuses their traces; XLA inlines
nested jits. This script measures, each in a fresh process (jit's caches are per process):

- `lower`: `Phases.lower` for a config and seed count (trace and lower every program, no
  compilation), with the traces of one world's step and reset counted;
- `step`: a jitted scan of `BatchEnv.step` over random actions, its first call (trace, compile,
  run) and its steady time, and the largest difference of the two variants' qpos after it.

Examples:
  python experiments/bench_trace.py --out results/bench_trace_cpu.json
  python experiments/bench_trace.py --config qc_fql --seeds 5 --set env.impl=warp \\
      env.batch_mode=vmap --skip-step
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

VARIANTS = ("nested", "inline")


def _patch(variant: str) -> dict:
    """Counts traces of one world's step and reset; `inline` traces them at every call site."""
    from iil_jax.envs import WindowInsertionEnv

    traces = {"step": 0, "reset": 0}
    for name in traces:
        original = getattr(WindowInsertionEnv, f"_{name}")

        def counted(self, *args, _original=original, _name=name, **kwargs):
            traces[_name] += 1
            return _original(self, *args, **kwargs)

        setattr(WindowInsertionEnv, f"_{name}", counted)
    if variant == "inline":
        init = WindowInsertionEnv.__init__

        def inline_init(self, *args, **kwargs):
            init(self, *args, **kwargs)
            self._jit_step, self._jit_reset = self._step, self._reset
            self._jit_arm_dynamics = self._arm_dynamics

        WindowInsertionEnv.__init__ = inline_init
    return traces


def child_lower(variant: str, config: str, seeds: int, sets: list[str]) -> dict:
    traces = _patch(variant)
    from iil_jax import config as config_lib
    from iil_jax import resources
    from iil_jax.training import loop

    cfg = config_lib.load_config(resources.config_path(config), sets)
    phases = loop.compile_phases(cfg, seeds)
    t0 = time.perf_counter()
    lowered = dict(phases.lower(loop.seed_keys(tuple(range(seeds))), loop.recorded_demos(cfg)))
    return {"lower_s": time.perf_counter() - t0, "programs": list(lowered), "traces": traces}


def child_step(variant: str, worlds: int, steps: int, repeats: int) -> dict:
    traces = _patch(variant)
    import jax
    import numpy as np

    from iil_jax.envs import ACTION_DIM, BatchEnv, EnvConfig, WindowInsertionEnv

    batch = BatchEnv(WindowInsertionEnv(EnvConfig()), worlds)

    @jax.jit
    def roll(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (worlds, ACTION_DIM), minval=-1.0, maxval=1.0)
            return batch.step(s, a), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    t0 = time.perf_counter()
    state = jax.block_until_ready(roll(jax.jit(batch.reset)(jax.random.key(0)), jax.random.key(1)))
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(roll(state, jax.random.key(2 + i)))
        times.append(time.perf_counter() - t0)
    return {
        "first_call_s": first,
        "steady_s": float(np.median(times)),
        "env_steps_per_s": worlds * steps / float(np.median(times)),
        "qpos": np.asarray(state.data.qpos).tolist(),
        "traces": traces,
    }


def _run_child(argv: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", *argv], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise SystemExit(f"child {argv} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--config", default="default", help="a packaged config's name")
    p.add_argument("--seeds", type=int, default=1, help="seeds of the sweep (folded worlds)")
    p.add_argument("--set", nargs="*", default=[], help="config overrides KEY=VALUE")
    p.add_argument("--worlds", type=int, default=8, help="step part: worlds")
    p.add_argument("--steps", type=int, default=20, help="step part: control steps per call")
    p.add_argument("--repeats", type=int, default=4, help="step part: timed calls")
    p.add_argument("--skip-step", action="store_true", help="measure the tracing only")
    p.add_argument("--out", default="", help="write the results as JSON here")
    p.add_argument("--child", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        part, variant, *rest = args.child
        if part == "lower":
            result = child_lower(variant, rest[0], int(rest[1]), rest[2:])
        else:
            result = child_step(variant, *map(int, rest))
        print(json.dumps(result))
        return

    import jax
    import numpy as np

    result = {
        "config": args.config, "seeds": args.seeds, "set": args.set,
        "backend": jax.default_backend(), "jax": jax.__version__,
    }  # fmt: skip
    for variant in VARIANTS:
        low = _run_child(["lower", variant, args.config, str(args.seeds), *args.set])
        result[f"lower_{variant}"] = low
        print(f"{variant:>6}: traced and lowered {', '.join(low['programs'])} in "
              f"{low['lower_s']:.1f} s; one world's step traced {low['traces']['step']}x, "
              f"reset {low['traces']['reset']}x", flush=True)  # fmt: skip
    ratio = result["lower_inline"]["lower_s"] / result["lower_nested"]["lower_s"]
    print(f"tracing: nested takes 1/{ratio:.2f} of inline's time")
    if not args.skip_step:
        step = {v: _run_child(["step", v, str(args.worlds), str(args.steps), str(args.repeats)])
                for v in VARIANTS}  # fmt: skip
        diff = float(np.max(np.abs(np.subtract(step["nested"]["qpos"], step["inline"]["qpos"]))))
        for v, r in step.items():
            print(f"{v:>6}: first call {r['first_call_s']:.1f} s, steady {r['steady_s']:.3f} s "
                  f"per {args.steps} steps of {args.worlds} worlds "
                  f"({r['env_steps_per_s']:.0f} env steps/s)")  # fmt: skip
        print(f"largest |qpos difference| after {args.repeats + 1} calls: {diff:.3g}")
        result["step"] = {v: {k: x for k, x in r.items() if k != "qpos"} for v, r in step.items()}
        result["step"]["max_abs_qpos_diff"] = diff
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
