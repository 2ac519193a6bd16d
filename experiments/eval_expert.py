"""Success rate and time to seat of the scripted installer alone, over the full randomisation.

Every world runs its first episode (random initial condition: +-5 mm, +-5 deg, mu ~ U[0.4, 0.8]
per buck surface) to its end within the 600-step horizon, in one jitted while loop over a
BatchEnv. Reported: success rate (with a 95% Wilson interval), median / p90 time to seat,
recoveries per episode, the split of pivot directions (multimodality), peak contact force, and
the failure kinds. Run it for the perfect-aim expert (the default) and for the human-aim expert
that records demonstrations (--aim human).

Examples:
  python experiments/eval_expert.py --episodes 16                         # CPU, ~2-4 min
  python experiments/eval_expert.py --episodes 1000 --aim human --out eval_expert.json   # GPU
  python experiments/eval_expert.py --episodes 1000 --chunk 50 --aim human   # CPU, ~1 hour
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import jax
import numpy as np

from iil_jax.envs import BatchEnv, EnvConfig, SceneConfig, WindowInsertionEnv
from iil_jax.installer.config import HUMAN_AIM, InstallerConfig
from iil_jax.installer.expert import Installer
from iil_jax.installer.rollouts import evaluate_expert
from iil_jax.training.evaluator import wilson_interval


def summarise(stats: dict, control_dt: float) -> dict:
    """Host-side table from the per-world arrays of `evaluate_expert`."""
    s = {k: np.asarray(v) for k, v in stats.items()}
    n = len(s["success"])
    ok = s["success"]
    steps_ok = s["steps"][ok]
    k = int(ok.sum())
    lo, hi = wilson_interval(k, n)
    pivots = int(s["pivots_left"].sum() + s["pivots_right"].sum())
    return {
        "episodes": n,
        "success_rate": k / n,
        "success_ci95": [lo, hi],
        "median_time_to_seat_s": float(np.median(steps_ok) * control_dt) if k else None,
        "p90_time_to_seat_s": float(np.percentile(steps_ok, 90) * control_dt) if k else None,
        "mean_steps": float(s["steps"].mean()),
        "episodes_with_recovery": float((s["recoveries"] > 0).mean()),
        "recoveries_per_episode": float(s["recoveries"].mean()),
        "pivot_left_fraction": float(s["pivots_left"].sum() / pivots) if pivots else None,
        "pivots": pivots,
        "peak_force_median_N": float(np.median(s["peak_force"])),
        "peak_force_max_N": float(s["peak_force"].max()),
        # impl=warp: the share of the episodes' control steps in which Newton stopped at its limit
        "solver_iteration_limit_share": (
            float(s["solver_limit_steps"].sum() / s["steps"].sum())
            if "solver_limit_steps" in s
            else None
        ),
        "failures": {
            "timeout": int((s["truncated"] & ~s["diverged"]).sum()),
            "diverged": int(s["diverged"].sum()),
            "dropped": int((s["terminated"] & ~ok).sum()),
            "unfinished": int((~s["finished"]).sum()),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=16, help="worlds, one episode each")
    parser.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="run the episodes in batches of this many worlds, one after another (CPU: a batch "
        "steps until its slowest episode ends, so small batches waste less; each batch draws "
        "its starts from a key folded from --seed, so they differ from one batch's); 0: all",
    )
    parser.add_argument("--aim", choices=("perfect", "human"), default="perfect")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--staging-gap",
        type=float,
        default=None,
        help="override env.scene.staging_gap (m), e.g. 0.05 so that no start touches the buck",
    )
    parser.add_argument("--impl", default="jax", help="MJX implementation (jax or warp)")
    parser.add_argument("--horizon", type=int, default=600, help="episode cap (the paper's: 600)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument(
        "--per-world", action="store_true", help="also store every world's arrays in the JSON"
    )
    args = parser.parse_args()
    if args.episodes < 1 or args.chunk < 0:
        parser.error("--episodes must be >= 1 and --chunk >= 0")

    scene = SceneConfig() if args.staging_gap is None else SceneConfig(staging_gap=args.staging_gap)
    chunk = min(args.chunk or args.episodes, args.episodes)
    env_cfg = EnvConfig(impl=args.impl, num_envs=chunk, horizon=args.horizon, scene=scene)
    env = WindowInsertionEnv(env_cfg)
    overrides = HUMAN_AIM if args.aim == "human" else {}
    installer = Installer.make(env, InstallerConfig(**overrides))
    batch_env = BatchEnv(env, chunk)
    run = jax.jit(lambda key: evaluate_expert(installer, batch_env, key))

    t0 = time.perf_counter()
    compiled = run.lower(jax.random.key(args.seed)).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    # one batch: the seed's key as it is; several: a key folded from it per batch
    batches = math.ceil(args.episodes / chunk)
    keys = (
        [jax.random.key(args.seed)]
        if batches == 1
        else [jax.random.fold_in(jax.random.key(args.seed), i) for i in range(batches)]
    )
    parts = []
    for i, key in enumerate(keys):
        parts.append(jax.device_get(compiled(key)))
        if batches > 1:
            print(
                f"  batch {i + 1}/{batches}: {int(parts[-1]['success'].sum())}/{chunk} seated "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    stats = {k: np.concatenate([p[k] for p in parts])[: args.episodes] for k in parts[0]}
    run_s = time.perf_counter() - t0

    result = summarise(stats, env.cfg.control_dt)
    result.update(
        {
            "aim": args.aim,
            "installer_config": dataclasses.asdict(installer.cfg),
            "seed": args.seed,
            "impl": args.impl,
            "chunk": chunk,
            "horizon": args.horizon,
            "staging_gap": env.cfg.scene.staging_gap,
            "device": str(jax.devices()[0]),
            "compile_s": compile_s,
            "run_s": run_s,
            "date": time.strftime("%Y-%m-%d"),
        }
    )
    rows = [
        ("episodes", result["episodes"]),
        (
            "success rate",
            f"{result['success_rate']:.3f}  (95% CI {lo:.3f}-{hi:.3f})"
            if (lo := result["success_ci95"][0]) is not None and (hi := result["success_ci95"][1])
            else result["success_rate"],
        ),
        ("median time to seat (s)", result["median_time_to_seat_s"]),
        ("p90 time to seat (s)", result["p90_time_to_seat_s"]),
        ("episodes with a recovery", f"{result['episodes_with_recovery']:.3f}"),
        ("recoveries / episode", f"{result['recoveries_per_episode']:.2f}"),
        ("pivots left / all", f"{result['pivot_left_fraction']} of {result['pivots']}"),
        (
            "peak force median / max (N)",
            f"{result['peak_force_median_N']:.0f} / {result['peak_force_max_N']:.0f}",
        ),
        ("steps at the solver's limit", result["solver_iteration_limit_share"]),  # warp only
        ("failures", result["failures"]),
        ("compile / run (s)", f"{compile_s:.0f} / {run_s:.0f}"),
        ("device", result["device"]),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"expert ({args.aim} aim)")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    if args.per_world:
        result["per_world"] = {k: np.asarray(v).tolist() for k, v in stats.items()}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
