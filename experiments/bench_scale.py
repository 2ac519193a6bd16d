"""Weak scaling of one training run over devices: env steps/s and updates/s against device count.

For each device count N the trainer's own programs (`training.loop.compile_phases`) run a config
whose world batch and learner batch grow with N (`--worlds-per-device`, `--batch-per-device`),
with ``mesh.devices=N``: a collection epoch of ``--steps`` control steps of every world with
control sharing, then ``--updates`` online updates. After one call of each that compiles, it
times ``--repeats`` more (``block_until_ready``) and reports

    env steps/s = N x worlds-per-device x steps / epoch time
    updates/s   = updates / update time (each update on N x batch-per-device samples)
    efficiency  = throughput(N) / (N x throughput(1))   (weak scaling; 1.0 is perfect)

measured in one process, so every count runs on the same machine. One device is the
unsharded trainer itself (``mesh.devices=1`` builds no mesh). ``--mesh-on-one`` also times one
device through the sharded programs (``mesh.force=true``: a mesh of one device) and reports

    sharded-path ratio = epoch time on a 1-device mesh / epoch time unsharded

what the sharding costs where there is nothing to split (issue 21's aim: within 5%).

With ``--seeds 1,5`` each device count also runs a sweep of that many seeds (one program: the
learners vmapped over seeds, their worlds folded into one physics batch) and reports

    epoch time ratio = (collect + update time of S seeds) / (that of 1 seed)

the cost of S seeds against one run (an ideal fold of cheap learners is near 1; S separate
runs would be S).

Usage::

    python experiments/bench_scale.py --devices 1,2,4,8 --impl warp --out scale.json
    python experiments/bench_scale.py --devices 1 --seeds 1,5 --impl warp --out seeds.json
    python experiments/bench_scale.py --devices 1 --mesh-on-one --impl warp --out mesh1.json
    # CPU, to try it: XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
    #   python experiments/bench_scale.py --devices 1,2,4 --worlds-per-device 2 --steps 4 \\
    #   --updates 4 --batch-per-device 16 --hidden 32 --horizon-steps 40
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from iil_jax import config as config_lib
from iil_jax.training import loop


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default="1,2,4,8", help="comma list of device counts")
    parser.add_argument("--config", default="configs/qc_fql.yaml")
    parser.add_argument("--impl", default="jax", help="env.impl: jax or warp")
    parser.add_argument("--seeds", default="1", help="comma list of seed counts per sweep")
    parser.add_argument("--worlds-per-device", type=int, default=1024)
    parser.add_argument("--batch-per-device", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20, help="control steps per epoch")
    parser.add_argument("--updates", type=int, default=200, help="updates per update call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after warm-up")
    parser.add_argument("--hidden", type=int, default=0, help="network width (0: the config's)")
    parser.add_argument("--horizon-steps", type=int, default=0, help="env.horizon (0: config)")
    parser.add_argument("--set", nargs="*", default=[], help="further KEY=VALUE overrides")
    parser.add_argument(
        "--mesh-on-one", action="store_true", help="also one device through the sharded path"
    )
    parser.add_argument("--out", default=None, help="write results as JSON here")
    return parser.parse_args()


def _timed(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times


def measure(args: argparse.Namespace, devices: int, seeds: int = 1, mesh: bool = False) -> dict:
    """One (devices, seeds) point: worlds and batch per seed grow with the device count
    (`mesh`: one device on a mesh of its own, the sharded programs)."""
    worlds = args.worlds_per_device * devices
    batch = args.batch_per_device * devices
    overrides = [
        f"env.impl={args.impl}",
        f"env.num_envs={worlds}",
        f"agent.batch_size={batch}",
        f"mesh.devices={devices}",
        f"mesh.force={str(mesh).lower()}",
        f"train.steps_per_epoch={args.steps}",
        f"train.num_demos={min(worlds, 20)}",
        *args.set,
    ]
    if args.hidden:
        width = f"[{args.hidden},{args.hidden}]"
        overrides += [f"agent.actor_hidden_dims={width}", f"agent.critic_hidden_dims={width}"]
    if args.horizon_steps:
        overrides.append(f"env.horizon={args.horizon_steps}")
    cfg = config_lib.load_config(args.config, overrides)
    t0 = time.perf_counter()
    ph = loop.compile_phases(cfg, seeds)
    state, _ = ph.init(loop.seed_keys(tuple(range(seeds))))
    share_on, active = jnp.asarray(True), jnp.asarray(args.steps, jnp.int32)
    box = {"state": state}

    def collect():
        box["state"], records = ph.collect(box["state"], args.steps, share_on, active)
        return box["state"].online, records

    def update():
        box["state"], info = ph.update(box["state"], args.updates, "online")
        return box["state"].agent, info

    jax.block_until_ready((collect(), update()))  # compiles both programs
    setup_s = time.perf_counter() - t0
    collect_s = statistics.median(_timed(collect, args.repeats))
    update_s = statistics.median(_timed(update, args.repeats))
    return {
        "devices": devices,
        "mesh": ph.mesh is not None,
        "seeds": seeds,
        "worlds": worlds,
        "batch": batch,
        "setup_s": setup_s,
        "collect_s": collect_s,
        "update_s": update_s,
        "env_steps_per_s": seeds * worlds * args.steps / collect_s,  # over all seeds
        "updates_per_s": args.updates / update_s,  # each seed's learner takes that many
    }


def main() -> None:
    args = parse_args()
    counts = [int(c) for c in args.devices.split(",")]
    sweeps = [int(c) for c in args.seeds.split(",")]
    rows = [measure(args, n, s) for n in counts for s in sweeps]
    if args.mesh_on_one and 1 in counts:
        rows += [measure(args, 1, s, mesh=True) for s in sweeps]
    find = lambda n, mesh, seeds: next(
        (o for o in rows if (o["devices"], o["mesh"], o["seeds"]) == (n, mesh, seeds)), None
    )
    base = find(1, False, 1)
    epoch = lambda r: r["collect_s"] + r["update_s"]
    for r in rows:
        n, alone = r["devices"], find(r["devices"], r["mesh"], 1)
        note = ""
        if n == 1 and r["mesh"]:
            r["sharded_path_ratio"] = epoch(r) / epoch(find(1, False, r["seeds"]))
            note = f", on a 1-device mesh: epoch time {r['sharded_path_ratio']:.3f}x unsharded"
        elif base is not None and r["seeds"] == 1:
            r["env_efficiency"] = r["env_steps_per_s"] / (n * base["env_steps_per_s"])
            # an update of N devices takes N times the samples: samples/s over N x one's
            r["update_efficiency"] = r["updates_per_s"] / base["updates_per_s"]
            note = (
                f", efficiency env {r['env_efficiency']:.2f}, updates {r['update_efficiency']:.2f}"
            )
        if alone is not None and r["seeds"] > 1 and not r["mesh"]:
            r["epoch_time_ratio"] = epoch(r) / epoch(alone)
            note = f", epoch time {r['epoch_time_ratio']:.2f}x one seed's"
        print(
            f"{n} device(s), {r['seeds']} seed(s): {r['worlds']} worlds per seed, "
            f"{r['env_steps_per_s']:,.0f} env steps/s, {r['updates_per_s']:,.1f} updates/s of "
            f"batch {r['batch']}{note}"
        )
    result = {
        "device": jax.devices()[0].device_kind,
        "platform": jax.default_backend(),
        "jax": jax.__version__,
        "args": vars(args),
        "rows": rows,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
