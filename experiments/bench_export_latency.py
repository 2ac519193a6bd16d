"""Batch-1 inference latency of exported Torch policies against the JAX actors they came from.

For each config it builds a QC-FQL agent with ``create`` (latency does not depend on the weight
values), exports it with its flow teacher (the export checks Torch/JAX parity on the way) and
times, at batch 1 on the CPU:

* ``torch_student`` / ``torch_teacher``: the exported module, noise drawn by torch
  (``policy(obs)``, ``policy.teacher(obs, torch.randn(...))``) under ``torch.inference_mode``;
* ``jax_student`` / ``jax_teacher``: the agent's own ``jax.jit(agent.sample_actions)`` and
  ``jax.jit(agent.sample_teacher)`` (``flow_steps`` Euler steps), with ``block_until_ready``.

One call is one action chunk (10 control steps at 10 Hz with h = 10), so a policy meets the
paper's 10 Hz whenever a call takes under 100 ms (or under 1 s if chunks are executed open-loop).
Prints one JSON object.

    python experiments/bench_export_latency.py                        # default and qc_fql sizes
    python experiments/bench_export_latency.py --configs qc_fql --obs state,pixels --reps 100
    python experiments/bench_export_latency.py --torch-threads 1   # steadier on shared cores
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import torch

from iil_jax import config as config_lib
from iil_jax import export
from iil_jax.agents import QCFQLAgent
from iil_jax.envs import ACTION_DIM

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="default,qc_fql", help="comma list of configs/*.yaml")
    parser.add_argument("--obs", default="state", help="comma list: state, pixels (128x128)")
    parser.add_argument("--reps", type=int, default=200, help="timed calls per measurement")
    parser.add_argument("--warmup", type=int, default=10, help="untimed calls first")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def time_calls(fn: Callable[[], Any], reps: int, warmup: int) -> dict[str, float]:
    """Median, p90 and min wall time of ``fn()`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    return {
        "median_ms": round(statistics.median(times), 3),
        "p90_ms": round(times[int(0.9 * (len(times) - 1))], 3),
        "min_ms": round(times[0], 3),
    }


def measure(name: str, obs_mode: str, args: argparse.Namespace) -> dict[str, Any]:
    cfg = config_lib.load_config(CONFIGS / f"{name}.yaml")
    # set after loading: the env rejects pixels until rendering exists, the policy side is
    # measured all the same (128x128 cameras, the config's ResNet-10 encoder)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, obs_mode=obs_mode))
    spec = export.default_obs_spec(cfg)
    example = {k: jnp.zeros((1, *shape), dtype) for k, (shape, dtype) in spec.items()}
    key_agent, key_act = jax.random.split(jax.random.key(args.seed))
    # init runs once: compiled without XLA's optimisation passes, which take minutes on a CPU
    create = jax.jit(QCFQLAgent.create, static_argnums=(2, 3))
    create = create.lower(key_agent, example, ACTION_DIM, cfg.agent).compile(
        {"xla_backend_optimization_level": 0}
    )
    agent = create(key_agent, example)

    with tempfile.TemporaryDirectory() as out:
        export.export_agent(cfg, agent, out, teacher=True)  # raises if parity fails
        policy = export.load_exported(out)

    obs = export.random_obs(spec, batch=1, seed=args.seed)
    obs_t = {k: torch.from_numpy(v) for k, v in obs.items()}
    obs_j = {k: jnp.asarray(v) for k, v in obs.items()}
    student, teacher = jax.jit(agent.sample_actions), jax.jit(agent.sample_teacher)

    def torch_student():
        with torch.inference_mode():
            return policy(obs_t)

    def torch_teacher():
        with torch.inference_mode():
            return policy.teacher(obs_t, torch.randn(1, policy.noise_dim))

    c = cfg.agent
    return {
        "config": f"configs/{name}.yaml",
        "obs": obs_mode,
        "actor_hidden_dims": list(c.actor_hidden_dims),
        "horizon": c.horizon,
        "flow_steps": c.flow_steps,
        "torch_student": time_calls(torch_student, args.reps, args.warmup),
        "torch_teacher": time_calls(torch_teacher, args.reps, args.warmup),
        "jax_student": time_calls(
            lambda: student(obs_j, key_act).block_until_ready(), args.reps, args.warmup
        ),
        "jax_teacher": time_calls(
            lambda: teacher(obs_j, key_act).block_until_ready(), args.reps, args.warmup
        ),
    }


def main() -> None:
    args = parse_args()
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    load_before = os.getloadavg()[0]
    results = [
        measure(name, obs_mode, args)
        for name in args.configs.split(",")
        for obs_mode in args.obs.split(",")
    ]
    print(
        json.dumps(
            {
                "device": jax.devices()[0].device_kind,
                "torch": torch.__version__,
                "torch_threads": torch.get_num_threads(),
                "jax": jax.__version__,
                "batch": 1,
                # other processes on the cores inflate medians and, most of all, tails
                "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
                "reps": args.reps,
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
