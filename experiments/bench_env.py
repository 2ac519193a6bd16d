"""Throughput of the window-insertion env against batch size, per MJX implementation.

For each impl and batch size B it times, after compilation:
  * env     : BatchEnv.step (OSC at 500 Hz in jnp + 50 MJX substeps + observation + auto-reset)
  * bare    : 50 plain `mjx.step` substeps with fixed torques (no OSC, no observation)
and, once, MuJoCo C through `mujoco.rollout` on all CPU threads of this machine stepping the same
scene with the same fixed torques. Every rate is physics steps per second (one step = 2 ms of
simulated time); env rates are also given in control steps per second. Ratios are printed against
MuJoCo C measured in the same run.

Examples:
  python experiments/bench_env.py --impl jax --batch 1,2,4 --control-steps 5        # CPU
  python experiments/bench_env.py --impl jax,warp --batch 1024,4096,16384          # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv


def median_time(fn, *args, repeats: int) -> float:
    """Median wall time of fn(*args) after one warm-up call (compilation excluded)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_env(impl: str, batch: int, control_steps: int, repeats: int, batch_mode: str) -> dict:
    cfg = EnvConfig(impl=impl, batch_mode=batch_mode, num_envs=batch)
    env = WindowInsertionEnv(cfg)
    benv = BatchEnv(env)
    state = jax.jit(benv.reset)(jax.random.key(0))
    # a slow push with some noise: contact-rich, few resets
    actions = (
        jax.random.uniform(jax.random.key(1), (control_steps, batch, 7), minval=-0.3, maxval=0.3)
        .at[..., 0]
        .add(0.4)
        .at[..., 6]
        .set(1.0)
    )

    @jax.jit
    def run(state, actions):
        return jax.lax.scan(lambda s, a: (benv.step(s, a), None), state, actions)[0]

    t0 = time.perf_counter()
    jax.block_until_ready(run(state, actions))
    compile_s = time.perf_counter() - t0
    sec = median_time(run, state, actions, repeats=repeats)
    n_ctrl = batch * control_steps
    # bare physics: same worlds, fixed torques, no controller
    m = env.step_model
    tau = jnp.asarray(np.zeros(m.nu, np.float32))
    batched = benv.batch_mode

    def substeps(d):
        d = d.replace(ctrl=tau)
        return jax.lax.scan(
            lambda d, _: (mjx.step(m, d), None), d, None, length=cfg.n_substeps * control_steps
        )[0]

    bare_fn = jax.jit(
        jax.vmap(substeps) if batched == "vmap" else (lambda d: jax.lax.map(substeps, d))
    )
    bare = median_time(bare_fn, state.data, repeats=repeats)
    return {
        "impl": impl,
        "batch": batch,
        "batch_mode": batched,
        "compile_s": round(compile_s, 1),
        "env_control_steps_per_s": n_ctrl / sec,
        "env_physics_steps_per_s": n_ctrl * cfg.n_substeps / sec,
        "bare_physics_steps_per_s": n_ctrl * cfg.n_substeps / bare,
    }


def bench_mujoco_c(batch: int, nstep: int, threads: int) -> float:
    env = WindowInsertionEnv(EnvConfig())
    m = env.mj_model
    d = mujoco.MjData(m)
    state0 = jax.jit(env.reset)(jax.random.key(0))
    d.qpos[:] = np.asarray(state0.data.qpos)
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    for i in range(batch):
        mujoco.mj_getState(m, d, init[i], spec)
    ctrl = np.zeros((batch, nstep, m.nu))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    rollout.rollout(m, datas, init, ctrl[:, :10])  # warm-up
    t = time.perf_counter()
    rollout.rollout(m, datas, init, ctrl)
    return batch * nstep / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--impl", default="jax", help="comma list of MJX impls: jax,warp")
    p.add_argument("--batch", default="1,2,4", help="comma list of batch sizes")
    p.add_argument("--control-steps", type=int, default=5, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch-mode", default="auto", choices=["auto", "vmap", "map"])
    p.add_argument("--c-batch", type=int, default=64, help="worlds for the MuJoCo C baseline")
    p.add_argument("--c-steps", type=int, default=500, help="physics steps per C world")
    p.add_argument("--out", default=None, help="write results as JSON here")
    args = p.parse_args()

    threads = os.cpu_count() or 1
    c_rate = bench_mujoco_c(args.c_batch, args.c_steps, threads)
    device = jax.devices()[0]
    print(
        f"device: {device.device_kind} ({jax.default_backend()}), host: {platform.processor()}, "
        f"{threads} threads; jax {jax.__version__}, mujoco {mujoco.__version__}"
    )
    print(f"MuJoCo C rollout, {threads} threads, {args.c_batch} worlds: {c_rate:,.0f} physics/s")
    rows = []
    header = (
        f"{'impl':5s} {'B':>7s} {'mode':5s} {'compile s':>9s} {'env ctrl/s':>11s} "
        f"{'env phys/s':>12s} {'bare phys/s':>12s} {'env/C':>7s} {'bare/C':>7s}"
    )
    print(header)
    for impl in args.impl.split(","):
        for b in (int(x) for x in args.batch.split(",")):
            r = bench_env(impl, b, args.control_steps, args.repeats, args.batch_mode)
            r["env_over_c"] = r["env_physics_steps_per_s"] / c_rate
            r["bare_over_c"] = r["bare_physics_steps_per_s"] / c_rate
            rows.append(r)
            print(
                f"{impl:5s} {b:7d} {r['batch_mode']:5s} {r['compile_s']:9.1f} "
                f"{r['env_control_steps_per_s']:11,.0f} {r['env_physics_steps_per_s']:12,.0f} "
                f"{r['bare_physics_steps_per_s']:12,.0f} {r['env_over_c']:7.3f} "
                f"{r['bare_over_c']:7.3f}",
                flush=True,
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "device": device.device_kind,
                    "threads": threads,
                    "mujoco_c": c_rate,
                    "config": dataclasses.asdict(EnvConfig()),
                    "rows": rows,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
