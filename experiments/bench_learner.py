"""Learner throughput: gradient updates per second for QC-FQL and SAC, on state or pixels.

Each measurement runs ``--iters`` updates inside one jitted ``lax.scan`` (the way the trainer
calls the learner), after a warm-up call that compiles and runs once, and times ``--repeats``
further calls with ``block_until_ready``. Two modes:

* ``learner``: the same fixed batch every step (pure update cost);
* ``replay``: a fresh ``sample_chunks`` draw from an on-device buffer every step (update plus
  chunk sampling, as in training).

With ``--pixels N`` the observation is the pixel mode's (two uint8 NxN cameras and the 18-D
proprio) through the paper-sized ResNet-10 encoder with random crops, and ``--encoder-dtype``
compares the backbone's compute dtypes (float32, bfloat16) in one process; ``--encoder-shared
false,true`` compares QC-FQL's encoder per network with one shared encoder, ``--encoder-freeze
false,true`` a trained backbone with a frozen (pretrained) one, and ``--unroll-flow`` QC-FQL's
looped and unrolled Euler teacher, and ``--scheduling concurrent,lhs`` the trainer's
CUDA-graph scheduling of an update's kernels (`UPDATE_COMPILER_OPTIONS`) with XLA:GPU's
default, in one process the same way. XLA reads
``XLA_FLAGS`` once per process, so ``--xla-flags`` runs each flag set (``;``-separated) in a
fresh process of this script, the sets alternated ``--rounds`` times, into one JSON; a set
that XLA rejects is reported and the others still run.

Usage::

    python experiments/bench_learner.py                       # defaults: batch 256, obs dim 40
    python experiments/bench_learner.py --batch 1024 --iters 500 --agents qc_fql
    python experiments/bench_learner.py --pixels 128 --agents qc_fql --modes replay \
        --encoder-dtype float32,bfloat16 --iters 20 --capacity 20000
    python experiments/bench_learner.py --pixels 128 --agents qc_fql --modes replay \
        --encoder-shared false,true --iters 20 --capacity 20000
    python experiments/bench_learner.py --pixels 128 --modes replay --encoder-freeze false,true \
        --iters 20 --capacity 20000
    python experiments/bench_learner.py --agents qc_fql --unroll-flow false,true --iters 500
    python experiments/bench_learner.py --agents qc_fql --modes learner --iters 500 \
        --scheduling concurrent,lhs --mlp-dtype bfloat16
    python experiments/bench_learner.py --agents qc_fql --modes learner --iters 500 --rounds 2 \
        --xla-flags "default;--xla_gpu_enable_command_buffer=" --out flags.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from iil_jax.agents import QCFQLAgent, QCFQLConfig, SACAgent, SACConfig
from iil_jax.agents.base import UPDATE_COMPILER_OPTIONS
from iil_jax.agents.networks import EncoderConfig
from iil_jax.data import replay


def parse_args() -> argparse.Namespace:
    # no abbreviations: --xla-flags strips its own options from the argv its children get
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--agents", default="qc_fql,sac", help="comma list: qc_fql, sac")
    parser.add_argument("--modes", default="learner,replay", help="comma list: learner, replay")
    parser.add_argument("--batch", type=int, default=256, help="batch size per update")
    parser.add_argument("--iters", type=int, default=200, help="updates per timed scan")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after warm-up")
    parser.add_argument("--obs-dim", type=int, default=40, help="state observation size")
    parser.add_argument("--act-dim", type=int, default=7, help="action size")
    parser.add_argument("--horizon", type=int, default=10, help="QC-FQL chunk length h")
    parser.add_argument(
        "--flow-steps", type=int, default=10, help="QC-FQL Euler steps of the teacher sample"
    )
    parser.add_argument("--num-envs", type=int, default=16, help="lockstep envs in the buffer")
    parser.add_argument("--capacity", type=int, default=100_000, help="buffer transitions")
    parser.add_argument("--pixels", type=int, default=0, help="camera side N (0: state obs)")
    parser.add_argument(
        "--encoder-dtype", default="float32", help="pixels: comma list of backbone dtypes"
    )
    parser.add_argument(
        "--encoder-shared",
        default="false",
        help="pixels, qc_fql: comma list of false (an encoder per network), true (one shared)",
    )
    parser.add_argument(
        "--encoder-freeze",
        default="false",
        help="pixels: comma list of false (the backbone learns), true (frozen, as pretrained)",
    )
    parser.add_argument(
        "--unroll-flow", default="default", help="qc_fql: comma list of default, false, true"
    )
    parser.add_argument(
        "--mlp-dtype", default="float32", help="qc_fql: compute dtype of the MLPs' hidden layers"
    )
    parser.add_argument(
        "--scheduling",
        default="concurrent",
        help="comma list: concurrent (the trainer's update programs: UPDATE_COMPILER_OPTIONS), "
        "lhs (XLA:GPU's default: a CUDA graph's kernels in its latency-hiding schedule's order)",
    )
    parser.add_argument("--augment-pad", type=int, default=4, help="pixels: random-crop pad")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--xla-flags",
        default=None,
        help='XLA_FLAGS sets separated by ";", each in a fresh process ("default": as inherited)',
    )
    parser.add_argument("--rounds", type=int, default=1, help="--xla-flags: runs of every set")
    parser.add_argument("--out", default=None, help="write results as JSON here")
    return parser.parse_args()


def _child_argv(argv: list[str]) -> list[str]:
    """This script's arguments without the options the flag comparison handles itself."""
    own, out, skip = ("--xla-flags", "--rounds", "--out"), [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in own:
            skip = True
        elif not arg.startswith(tuple(f"{o}=" for o in own)):
            out.append(arg)
    return out


def compare_flags(args: argparse.Namespace) -> None:
    """Every ``--xla-flags`` set in its own process, the sets alternated ``--rounds`` times;
    prints each child's table and writes every row, tagged with its flags and round."""
    sets = [s.strip() for s in args.xla_flags.split(";") if s.strip()]
    base = [sys.executable, __file__, *_child_argv(sys.argv[1:])]
    rows, failed, meta = [], [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for rnd, (i, flags) in itertools.product(range(args.rounds), enumerate(sets)):
            env = dict(os.environ)
            if flags != "default":
                env["XLA_FLAGS"] = flags
            out = Path(tmp) / f"{rnd}_{i}.json"
            print(f"== round {rnd}, XLA_FLAGS set {i}: {flags}", flush=True)
            proc = subprocess.run(
                [*base, "--out", str(out)], env=env, capture_output=True, text=True
            )
            print(proc.stdout, end="", flush=True)
            if proc.returncode:
                error = proc.stderr.strip().splitlines()[-3:]
                print(f"failed (status {proc.returncode}): {' | '.join(error)}", flush=True)
                failed.append({"xla_flags": flags, "round": rnd, "status": proc.returncode,
                               "error": error})  # fmt: skip
                continue
            result = json.loads(out.read_text())
            meta = {"device": result["device"], "jax": result["jax"]}
            rows += [{**r, "xla_flags": result["xla_flags"], "round": rnd} for r in result["rows"]]
    if args.out:
        with open(args.out, "w") as f:
            json.dump({**meta, "args": vars(args), "rows": rows, "failed": failed}, f, indent=1)


def random_obs(key: jax.Array, shape: tuple[int, ...], args: argparse.Namespace) -> dict:
    """State (``[*shape, obs_dim]``) or pixel observations (two uint8 cameras and proprio)."""
    if not args.pixels:
        return {"state": jax.random.normal(key, (*shape, args.obs_dim))}
    key_w, key_s, key_p = jax.random.split(key, 3)
    image = (*shape, args.pixels, args.pixels, 3)
    return {
        "wrist": jax.random.randint(key_w, image, 0, 256).astype(jnp.uint8),
        "side": jax.random.randint(key_s, image, 0, 256).astype(jnp.uint8),
        "proprio": jax.random.normal(key_p, (*shape, 18)),
    }


def random_buffer(key: jax.Array, args: argparse.Namespace) -> replay.ReplayBuffer:
    """A full buffer of random transitions with occasional episode ends (~1 per 100 steps)."""
    rows = args.capacity // args.num_envs
    key_obs, key_act, key_rew, key_end, key_kind = jax.random.split(key, 5)
    shape = (rows, args.num_envs)
    obs = random_obs(key_obs, shape, args)
    ends = jax.random.uniform(key_end, shape) < 0.01
    success = jax.random.uniform(key_kind, shape) < 0.5  # half the ends are time-outs
    history = replay.transition(
        observations=obs,
        actions=jax.random.uniform(key_act, (*shape, args.act_dim), minval=-1, maxval=1),
        rewards=(jax.random.uniform(key_rew, shape) < 0.01).astype(jnp.float32),
        terminated=ends & success,
        truncated=ends & ~success,
        intervened=jnp.zeros(shape, bool),
        next_observations=obs,
    )
    buffer = replay.init(jax.tree.map(lambda x: x[0], history), args.capacity)
    return jax.jit(replay.insert_sequence)(buffer, history)


UNROLL = {"default": None, "false": False, "true": True}  # QCFQLConfig.unroll_flow


def make_agent(
    name: str,
    key: jax.Array,
    example_obs: Any,
    args: argparse.Namespace,
    variant: tuple[str, str, str, str],
):
    """Agent with the default (paper-sized) networks and its chunk length; ``variant`` is
    (encoder dtype, encoder shared, backbone frozen, unroll). A frozen backbone keeps its
    random weights here: the speed does not depend on where they came from."""
    dtype, shared, frozen, unroll = variant
    encoder = EncoderConfig(dtype=dtype, shared=shared == "true", freeze_backbone=frozen == "true")
    common = {
        "batch_size": args.batch,
        "encoder": encoder,
        "augment_pad": args.augment_pad,
    }
    if name == "qc_fql":
        config = QCFQLConfig(
            horizon=args.horizon, flow_steps=args.flow_steps, unroll_flow=UNROLL[unroll],
            mlp_dtype=args.mlp_dtype, **common,
        )  # fmt: skip
        return QCFQLAgent.create(key, example_obs, args.act_dim, config), args.horizon
    if name == "sac":
        return SACAgent.create(key, example_obs, args.act_dim, SACConfig(**common)), 1
    raise ValueError(f"unknown agent {name!r}; valid: qc_fql, sac")


SCHEDULING = {"concurrent": UPDATE_COMPILER_OPTIONS, "lhs": {
    "xla_gpu_command_buffer_scheduling_mode": "LHS"}}  # fmt: skip


def build_run(mode: str, horizon: int, args: argparse.Namespace, scheduling: str) -> Callable:
    """A jitted ``run(agent, buffer, key) -> (agent, last_info)`` doing ``args.iters`` scanned
    updates, compiled with `scheduling`'s options (`SCHEDULING`). The buffer is an argument,
    not a closure, so it is not baked into the program."""

    def run(agent: Any, buffer: replay.ReplayBuffer, key: jax.Array) -> tuple[Any, dict]:
        key_fixed, key_steps = jax.random.split(key)
        fixed = replay.sample_chunks(buffer, key_fixed, args.batch, horizon, 0.99)

        def step(agent: Any, step_key: jax.Array) -> tuple[Any, dict[str, jax.Array]]:
            if mode == "learner":
                batch = fixed
            else:
                batch = replay.sample_chunks(buffer, step_key, args.batch, horizon, 0.99)
            return agent.update(batch)

        agent, infos = jax.lax.scan(step, agent, jax.random.split(key_steps, args.iters))
        return agent, jax.tree.map(lambda x: x[-1], infos)

    # Donation lets XLA update the agent in place on accelerators; CPU ignores it noisily.
    # no donation: a fresh agent's target critic aliases its critic's buffers (Polyak starts
    # from a copy only after the first update), and XLA refuses to donate one buffer twice
    return jax.jit(run, compiler_options=SCHEDULING[scheduling])


def time_calls(
    run: Callable, agent: Any, buffer: replay.ReplayBuffer, key: jax.Array, repeats: int
) -> tuple[float, list[float]]:
    """Warm up (compile + one run), then time ``repeats`` calls: (warm-up s, [call s])."""
    start = time.perf_counter()
    agent, info = jax.block_until_ready(run(agent, buffer, key))
    warmup = time.perf_counter() - start
    if not all(bool(jnp.isfinite(v)) for v in jax.tree.leaves(info)):
        raise FloatingPointError(f"non-finite metrics after warm-up: {info}")
    times = []
    for i in range(repeats):
        key_run = jax.random.fold_in(key, i + 1)
        start = time.perf_counter()
        agent, info = jax.block_until_ready(run(agent, buffer, key_run))
        times.append(time.perf_counter() - start)
    return warmup, times


def main() -> None:
    args = parse_args()
    if args.xla_flags is not None:
        compare_flags(args)
        return
    device = jax.devices()[0]
    # XLA_FLAGS (e.g. command buffers) change the compiled update: record them with the rates
    xla_flags = os.environ.get("XLA_FLAGS", "")
    print(f"device: {device.platform} {device.device_kind} | jax {jax.__version__}")
    print(f"XLA_FLAGS: {xla_flags or '(none)'}")
    obs_desc = f"pixels 2x{args.pixels}x{args.pixels}" if args.pixels else f"obs {args.obs_dim}"
    print(
        f"batch {args.batch} | {obs_desc} | act dim {args.act_dim} | h {args.horizon} | "
        f"{args.flow_steps} Euler steps | MLPs in {args.mlp_dtype} | "
        f"{args.iters} updates per scan | {args.repeats} timed repeats"
    )
    dtypes = args.encoder_dtype.split(",") if args.pixels else ["float32"]
    unrolls = args.unroll_flow.split(",")
    if bad := [u for u in unrolls if u not in UNROLL]:
        raise SystemExit(f"--unroll-flow: {bad[0]!r} is not one of {', '.join(UNROLL)}")
    shareds = args.encoder_shared.split(",") if args.pixels else ["false"]
    if bad := [u for u in shareds if u not in ("false", "true")]:
        raise SystemExit(f"--encoder-shared: {bad[0]!r} is not one of false, true")
    freezes = args.encoder_freeze.split(",") if args.pixels else ["false"]
    if bad := [u for u in freezes if u not in ("false", "true")]:
        raise SystemExit(f"--encoder-freeze: {bad[0]!r} is not one of false, true")
    schedulings = args.scheduling.split(",")
    if bad := [u for u in schedulings if u not in SCHEDULING]:
        raise SystemExit(f"--scheduling: {bad[0]!r} is not one of {', '.join(SCHEDULING)}")
    key_buffer, key_agent, key_run = jax.random.split(jax.random.key(args.seed), 3)
    buffer = random_buffer(key_buffer, args)
    example_obs = jax.tree.map(lambda x: x[:1], random_obs(key_buffer, (1,), args))
    header = (
        f"{'agent':<8} {'h':>3} {'mode':<8} {'dtype':<9} {'shared':<6} {'frozen':<6} "
        f"{'unroll':<7} {'schedule':<10} "
        f"{'updates/s':>10} {'ms/update':>10} {'warmup s':>9}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for name in args.agents.split(","):
        for mode in args.modes.split(","):
            if mode not in ("learner", "replay"):
                raise ValueError(f"unknown mode {mode!r}; valid: learner, replay")
            qc = name == "qc_fql"
            variants = itertools.product(
                dtypes, shareds if qc else ["false"], freezes, unrolls if qc else ["-"],
                schedulings,
            )  # fmt: skip
            for dtype, shared, frozen, unroll, scheduling in variants:
                agent, horizon = make_agent(
                    name, key_agent, example_obs, args, (dtype, shared, frozen, unroll)
                )
                run = build_run(mode, horizon, args, scheduling)
                warmup, times = time_calls(run, agent, buffer, key_run, args.repeats)
                per_call = statistics.median(times)
                rate = args.iters / per_call
                print(
                    f"{name:<8} {horizon:>3} {mode:<8} {dtype:<9} {shared:<6} {frozen:<6} "
                    f"{unroll:<7} {scheduling:<10} {rate:>10.1f} "
                    f"{1e3 * per_call / args.iters:>10.2f} {warmup:>9.1f}"
                )
                rows.append(
                    {"agent": name, "horizon": horizon, "mode": mode, "encoder_dtype": dtype,
                     "encoder_shared": shared, "encoder_frozen": frozen, "unroll_flow": unroll,
                     "scheduling": scheduling,
                     "updates_per_s": rate,
                     "ms_per_update": 1e3 * per_call / args.iters, "warmup_s": warmup,
                     "call_s": times}
                )  # fmt: skip
    if args.out:
        meta = {"device": f"{device.platform} {device.device_kind}", "jax": jax.__version__,
                "xla_flags": xla_flags}  # fmt: skip
        with open(args.out, "w") as f:
            json.dump({**meta, "args": vars(args), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
