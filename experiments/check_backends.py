"""Do the MJX backends agree on the task physics? Pinned seat and jam cases under a straight push.

Runs the same pinned initial conditions (one world each, batched) under `impl=jax` and
`impl=warp`, pushing along the insertion axis for `--steps` control steps, and prints per case:
seated or not, final insertion depth, largest contact force, deepest penetration, and the largest
panel-position difference between the backends over the trajectory.

  python experiments/check_backends.py --impls jax,warp --steps 25
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax.envs import BatchEnv, EnvConfig, InitialCondition, WindowInsertionEnv

CASES = {
    "aligned": ((0, 0, 0), (0, 0, 0)),
    "yaw2": ((0, 0, 0), (0, 0, 2.0)),
    "roll1": ((0, 0, 0), (1.0, 0, 0)),
    "yaw5": ((0, 0, 0), (0, 0, 5.0)),
    "yaw5_y3mm": ((0, 0.003, 0), (0, 0, 5.0)),
    "pitch3_z2mm": ((0, 0, -0.002), (0, 3.0, 0)),
}


def run(impl: str, steps: int) -> dict[str, np.ndarray]:
    env = WindowInsertionEnv(EnvConfig(impl=impl, num_envs=len(CASES)))
    benv = BatchEnv(env)
    inits = [InitialCondition.make(p, r) for p, r in CASES.values()]
    init = jax.tree.map(lambda *x: jnp.stack(x), *inits)
    push = jnp.tile(jnp.array([1.0, 0, 0, 0, 0, 0, 1.0]), (len(CASES), 1))

    @jax.jit
    def go(key):
        state = benv.reset(key, init)

        def body(s, _):
            s = env_step(s)
            pa = env.info.panel_qpos_adr
            return s, {
                "panel": s.data.qpos[:, pa : pa + 3],
                "success": s.info["success"],
                **s.metrics,
            }

        env_step = lambda s: jax.vmap(env.step)(s, push)  # no auto-reset: watch each case
        return jax.lax.scan(body, state, None, length=steps)[1]

    return jax.tree.map(np.asarray, go(jax.random.key(0)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--impls", default="jax,warp")
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    impls = args.impls.split(",")
    results = {impl: run(impl, args.steps) for impl in impls}
    ref = results[impls[0]]
    summary = {}
    print(
        f"{'case':12s} {'impl':5s} {'seated':>6s} {'depth mm':>9s} {'max F N':>8s} "
        f"{'max pen mm':>10s} {'max |dx| mm vs ' + impls[0]:>22s}"
    )
    for i, name in enumerate(CASES):
        for impl in impls:
            r = results[impl]
            row = {
                "seated": bool(r["success"][:, i].max() > 0),
                "depth_mm": float(r["env/insertion_depth"][-1, i] * 1e3),
                "max_force_N": float(r["env/max_contact_force"][:, i].max()),
                "max_penetration_mm": float(r["env/max_penetration"][:, i].max() * 1e3),
                "max_panel_diff_mm": float(
                    np.abs(r["panel"][:, i] - ref["panel"][:, i]).max() * 1e3
                ),
            }
            summary[f"{name}/{impl}"] = row
            print(
                f"{name:12s} {impl:5s} {row['seated']!s:>6s} {row['depth_mm']:9.2f} "
                f"{row['max_force_N']:8.1f} {row['max_penetration_mm']:10.3f} "
                f"{row['max_panel_diff_mm']:22.3f}"
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
