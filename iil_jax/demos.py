"""Record scripted-installer demonstrations: `python -m iil_jax.demos --num 20 --out DIR`.

Rolls the expert out over a batch of randomised worlds (one jitted, scanned program per round of
`--steps` lockstep steps; rounds repeat that same program until enough episodes succeeded), keeps
the successful episodes and writes them in the format of `iil_jax.data.demo_format`
(DIR/metadata.json and DIR/steps.npz). By default the expert aims like a human (`HUMAN_AIM`), so
the demonstrations contain jams and the recoveries that resolve them, pivoting left or right at
random. A run trains on the set with ``--set train.demos_path=DIR`` (Stage I's data instead of
the scripted demonstrator's).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import numpy as np

from iil_jax.data import demo_format
from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv
from iil_jax.installer.config import HUMAN_AIM, InstallerConfig
from iil_jax.installer.expert import PHASES, RECOVERY_PHASES, Installer
from iil_jax.installer.rollouts import expert_rollout, init_carry

EXTRAS = ("phase", "pivot_dir")  # per-step annotations stored with the demos


def record(
    installer: Installer,
    num: int,
    num_envs: int,
    steps: int,
    max_rounds: int,
    seed: int,
    log=print,
) -> tuple[list[demo_format.Episode], dict]:
    """Rolls out until `num` successful episodes are complete. Returns them and statistics."""
    batch_env = BatchEnv(installer.env, num_envs)
    start = jax.jit(lambda k: init_carry(installer, batch_env, k))
    roll = jax.jit(lambda c: expert_rollout(installer, batch_env, c, steps))
    carry = start(jax.random.key(seed))
    chunks: list[dict] = []
    t0 = time.perf_counter()
    episodes: list[demo_format.Episode] = []
    finished = 0
    for r in range(max_rounds):
        carry, rec = roll(carry)
        chunks.append(jax.device_get(rec))
        records = {
            k: (
                {m: np.concatenate([c[k][m] for c in chunks]) for m in chunks[0][k]}
                if isinstance(chunks[0][k], dict)
                else np.concatenate([c[k] for c in chunks])
            )
            for k in chunks[0]
        }
        episodes = demo_format.episodes_from_rollout(records, keep="success", extras=EXTRAS)
        finished = int(records["done"].sum())
        log(
            f"round {r + 1}: {len(records['done'])} steps x {num_envs} worlds, {finished} "
            f"episodes ended, {len(episodes)} successful ({time.perf_counter() - t0:.0f} s)"
        )
        if len(episodes) >= num:
            break
    stats = {"episodes_ended": finished, "episodes_successful": len(episodes)}
    return episodes[:num], stats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m iil_jax.demos", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--num", type=int, default=20, help="successful episodes to keep")
    parser.add_argument("--out", required=True, help="dataset directory to write")
    parser.add_argument("--num-envs", type=int, default=8, help="worlds rolled out in lockstep")
    parser.add_argument("--steps", type=int, default=100, help="lockstep steps per round")
    parser.add_argument("--max-rounds", type=int, default=30, help="give up after this many")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--aim",
        choices=("human", "perfect"),
        default="human",
        help="the expert's aim: a human's (jams and recoveries) or perfect (no jams)",
    )
    parser.add_argument("--impl", default="jax", help="MJX implementation: jax or warp")
    parser.add_argument(
        "--obs-mode",
        choices=("state", "privileged", "pixels"),
        default="state",
        help="the observations stored: those of the runs that will train on the set "
        "(train.demos_path; env.obs_mode must match)",
    )
    args = parser.parse_args(argv)
    for key in ("num", "num_envs", "steps", "max_rounds"):
        if getattr(args, key) < 1:
            parser.error(f"--{key.replace('_', '-')} must be >= 1")

    env_cfg = EnvConfig(impl=args.impl, num_envs=args.num_envs, obs_mode=args.obs_mode)
    env = WindowInsertionEnv(env_cfg)
    inst_cfg = InstallerConfig(**(HUMAN_AIM if args.aim == "human" else {}))
    installer = Installer.make(env, inst_cfg)
    episodes, stats = record(
        installer, args.num, args.num_envs, args.steps, args.max_rounds, args.seed
    )
    if len(episodes) < args.num:
        print(
            f"only {len(episodes)} of {args.num} successful episodes after {args.max_rounds} "
            "rounds; raise --max-rounds or --num-envs",
            file=sys.stderr,
        )
        if not episodes:
            return 1
    metadata = {
        "source": "scripted_expert",
        "aim": args.aim,
        "seed": args.seed,
        "num_envs": args.num_envs,
        "control_dt": env.cfg.control_dt,
        "env_config": dataclasses.asdict(env.cfg),
        "installer_config": dataclasses.asdict(inst_cfg),
        "phases": list(PHASES),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        **stats,
    }
    path = demo_format.save(args.out, episodes, metadata)
    loaded = demo_format.load(path, env.observation_spec())
    info = demo_format.summary(loaded)
    phases = loaded.extras["phase"]
    recov = np.isin(phases, RECOVERY_PHASES)
    print(
        f"wrote {path}: {info['episodes']} episodes, {info['steps']} steps "
        f"(mean {info['mean_length']:.1f}), obs {info['obs_modes']}, "
        f"{recov.mean():.1%} of steps in recovery"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
