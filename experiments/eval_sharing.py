"""Control sharing against no sharing, for a random policy and for the expert as the policy.

The worlds of one BatchEnv are split into four equal groups that run side by side in a single
jitted scan (one compilation): {random policy, expert policy} x {sharing on, sharing off}. With
sharing off the installer only watches (predicates and hazards are logged, it never drives).

* random policy: uniform actions in [-1, 1] for dp and dr, suction held (a released cup drops the
  panel within one control step, before any cue a watcher could act on; a policy that lets go is
  a separate failure the env already terminates on).
* expert policy: the scripted expert (perfect aim) with its own memory; sharing should hardly
  ever take over (target: intervention rate < 2%).

Reported per group: hazard events (force beyond the damage threshold, loaded tilt beyond the
damage angle inside the opening, suction lost) per 1,000 steps and per episode, intervention rate,
cumulative takeover time (s), which predicates started takeovers, successes per episode.

Examples:
  python experiments/eval_sharing.py --num-envs 8 --steps 200              # CPU, ~6 min
  python experiments/eval_sharing.py --num-envs 1024 --steps 600 --out eval_sharing.json   # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax.envs import BatchEnv, EnvConfig, SceneConfig, WindowInsertionEnv
from iil_jax.installer import expert as E
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.rollouts import split_keys
from iil_jax.installer.sharing import ControlSharing
from iil_jax.pytree import where_worlds

GROUPS = ("random/off", "random/on", "expert/off", "expert/on")


def make_run(sharing: ControlSharing, num_steps: int):
    """Returns run(key) -> per-step records (T, B) of the four-group experiment."""
    n = sharing.num_envs
    group = jnp.arange(n) % len(GROUPS)  # interleaved, so every group sees similar starts
    is_random = group < 2
    enabled = (group % 2) == 1
    cfg, geom = sharing.cfg, sharing.geom

    def policy_expert(ss, keys, mem):
        cues = perception.observe(ss.env)
        return jax.vmap(lambda c, k, m: E.expert_policy(cfg, geom, c, k, m))(cues, keys, mem)

    def run(key):
        key_reset, key_pol, key_loop = jax.random.split(key, 3)
        ss = sharing.reset(key_reset, enabled)
        cues = perception.observe(ss.env)
        pol_mem = jax.vmap(lambda c, k: E.init_memory(cfg, geom, c, k))(
            cues, jax.random.split(key_pol, n)
        )

        def body(carry, _):
            ss, pol_mem, keys = carry
            keys, k_rand, k_exp, k_init = split_keys(keys, 4)
            rand = jax.vmap(lambda k: jax.random.uniform(k, (7,), minval=-1.0, maxval=1.0))(k_rand)
            rand = rand.at[:, 6].set(1.0)
            exp_action, new_mem = policy_expert(ss, k_exp, pol_mem)
            # the policy's memory follows its own actions; where the installer drove, the
            # expert-policy simply re-reads the state next step (its phase logic is state-based)
            action = jnp.where(is_random[:, None], rand, exp_action)
            ss, out = sharing.step(ss, action)
            new_cues = perception.observe(ss.env)
            fresh = jax.vmap(lambda c, k: E.init_memory(cfg, geom, c, k))(new_cues, k_init)
            pol_mem = where_worlds(out["done"], fresh, new_mem)
            m = out["metrics"]
            rec = {
                "done": out["done"],
                "reward": out["transition"]["rewards"],
                "intervened": out["transition"]["intervened"],
                **{k: m[k] for k in m if not k.startswith("installer/episode/")},
                "episode_takeover_s": m["installer/episode/takeover_s"],
                "max_contact_force": ss.env.metrics["env/max_contact_force"],
            }
            return (ss, pol_mem, keys), rec

        keys = jax.random.split(key_loop, n)
        _, recs = jax.lax.scan(body, (ss, pol_mem, keys), None, length=num_steps)
        return recs

    return run, np.asarray(group)


def summarise(recs: dict, group: np.ndarray, control_dt: float) -> dict:
    r = {k: np.asarray(v) for k, v in recs.items()}
    out = {}
    for g, name in enumerate(GROUPS):
        cols = group == g
        steps = r["done"][:, cols].size
        episodes = int(r["done"][:, cols].sum())
        hazards = {h: int(r[f"installer/hazard/{h}"][:, cols].sum()) for h in P.HAZARDS}
        total = sum(hazards.values())
        triggers = {p: int(r[f"installer/trigger/{p}"][:, cols].sum()) for p in P.PREDICATES}
        fired = {p: float(r[f"installer/fired/{p}"][:, cols].mean()) for p in P.PREDICATES}
        force = r["max_contact_force"][:, cols]
        out[name] = {
            "worlds": int(cols.sum()),
            "steps": steps,
            "episodes_ended": episodes,
            "successes": int(r["reward"][:, cols].sum()),
            "hazard_events": hazards,
            "hazards_per_1000_steps": 1000.0 * total / steps,
            "hazards_per_episode": total / max(episodes, 1),
            "intervention_rate": float(r["intervened"][:, cols].mean()),
            "takeover_time_s": float(r["intervened"][:, cols].sum() * control_dt),
            "takeovers": int(r["installer/takeover_start"][:, cols].sum()),
            "takeover_triggers": triggers,
            "predicate_fire_rate": fired,
            "contact_force_p50_p99_max_N": [
                float(np.percentile(force, 50)),
                float(np.percentile(force, 99)),
                float(force.max()),
            ],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, default=8, help="multiple of 4 (four groups)")
    parser.add_argument("--steps", type=int, default=200, help="lockstep control steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--staging-gap",
        type=float,
        default=None,
        help="override env.scene.staging_gap (m), e.g. 0.05 so that no start touches the buck",
    )
    parser.add_argument("--impl", default="jax")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    if args.num_envs % len(GROUPS):
        parser.error("--num-envs must be a multiple of 4")

    scene = SceneConfig() if args.staging_gap is None else SceneConfig(staging_gap=args.staging_gap)
    env = WindowInsertionEnv(EnvConfig(impl=args.impl, num_envs=args.num_envs, scene=scene))
    installer = E.Installer.make(env)
    sharing = ControlSharing(installer, BatchEnv(env, args.num_envs))
    run, group = make_run(sharing, args.steps)
    run = jax.jit(run)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    compiled = run.lower(key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    recs = jax.block_until_ready(compiled(key))
    run_s = time.perf_counter() - t0

    result = {
        "groups": summarise(recs, group, env.cfg.control_dt),
        "num_envs": args.num_envs,
        "steps": args.steps,
        "seed": args.seed,
        "impl": args.impl,
        "staging_gap": env.cfg.scene.staging_gap,
        "installer_config": dataclasses.asdict(installer.cfg),
        "device": str(jax.devices()[0]),
        "compile_s": compile_s,
        "run_s": run_s,
        "date": time.strftime("%Y-%m-%d"),
    }
    header = f"{'group':<11} {'haz/1k st':>9} {'haz/ep':>7} {'interv.':>8} {'takeover s':>10} "
    header += f"{'episodes':>8} {'succ.':>5}  triggers"
    print(header)
    for name, g in result["groups"].items():
        trig = ", ".join(f"{k}={v}" for k, v in g["takeover_triggers"].items() if v)
        print(
            f"{name:<11} {g['hazards_per_1000_steps']:>9.1f} {g['hazards_per_episode']:>7.2f} "
            f"{g['intervention_rate']:>8.3f} {g['takeover_time_s']:>10.1f} "
            f"{g['episodes_ended']:>8d} {g['successes']:>5d}  {trig}"
        )
    for name, g in result["groups"].items():
        p50, p99, fmax = g["contact_force_p50_p99_max_N"]
        print(
            f"  {name} hazards: {g['hazard_events']}; force p50/p99/max {p50:.0f}/{p99:.0f}/"
            f"{fmax:.0f} N"
        )
    print(f"compile {compile_s:.0f} s, run {run_s:.0f} s on {result['device']}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
