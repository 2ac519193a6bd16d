"""`python -m iil_jax.train`: the three-stage installer-in-the-loop protocol (paper Sec. 3.2).

    Stage I    the scripted installer demonstrates; the agent is behaviour-cloned on the demos
    Stage II   non-updating warm-up: the agent acts, the online buffer fills, no gradient step
    Stage III  online learning with control sharing, 50/50 offline/online batches

Every phase is one jitted program: a scanned collection epoch (batched envs, the agent's chunk
execution, the installer), a scanned block of updates, a batched evaluation. The Python loop
below only logs, evaluates and checkpoints.

    python -m iil_jax.train                                # small CPU default (configs/default)
    python -m iil_jax.train --config configs/qc_fql.yaml --set env.num_envs=4096
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from flax import struct

from iil_jax import config as config_lib
from iil_jax.agents import FlowBCAgent, QCFQLAgent, SACAgent
from iil_jax.data import replay
from iil_jax.envs import ACTION_DIM, BatchEnv, WindowInsertionEnv
from iil_jax.installer import sharing
from iil_jax.installer.expert import Installer
from iil_jax.installer.rollouts import expert_rollout, init_carry
from iil_jax.outputs import RunLogger

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
AGENTS = {"qc_fql": QCFQLAgent, "sac": SACAgent, "flow_bc": FlowBCAgent}


def chunk_horizon(cfg: config_lib.Config) -> int:
    """Steps per action chunk the agent emits (1 for SAC)."""
    agent = cfg.agent
    if hasattr(agent, "policy"):  # flow BC wraps a QC-FQL policy config
        return agent.policy.horizon
    return getattr(agent, "horizon", 1)


def discount(cfg: config_lib.Config) -> float:
    agent = cfg.agent.policy if hasattr(cfg.agent, "policy") else cfg.agent
    return getattr(agent, "discount", 0.99)


@struct.dataclass
class Collector:
    """What collection epochs carry: the control-sharing state (which holds the batched env
    state) and each world's queue of open-loop action chunks."""

    share: sharing.SharingState
    queue: sharing.ChunkQueue


def make_train(cfg: config_lib.Config):
    """Builds the jitted phases for one config. Returns a namespace of pure functions."""
    env = WindowInsertionEnv(cfg.env)
    benv = BatchEnv(env)
    installer = Installer.make(env, cfg.installer)
    h = chunk_horizon(cfg)
    gamma = discount(cfg)
    batch_size = cfg.agent.batch_size if hasattr(cfg.agent, "batch_size") else 256
    control = sharing.ControlSharing(installer, benv)
    agent_cls = AGENTS[cfg.method["agent"]]

    def init(key: jax.Array):
        key_share, key_agent = jax.random.split(key)
        # the installer watches from the start; it may take over only in Stage III epochs of
        # methods with interventions (`collect`'s `share_on`)
        share = control.reset(key_share, enabled=jnp.zeros((benv.num_envs,), bool))
        agent = agent_cls.create(key_agent, share.env.obs, ACTION_DIM, cfg.agent)
        b = benv.num_envs
        example = {
            "obs": share.env.obs,
            "action": jnp.zeros((b, ACTION_DIM)),
            "reward": jnp.zeros(b),
            "terminated": jnp.zeros(b, bool),
            "truncated": jnp.zeros(b, bool),
            "intervened": jnp.zeros(b, bool),
            "next_obs": share.env.obs,
        }
        online = replay.init(example, cfg.train.buffer_capacity)
        return agent, online, Collector(share=share, queue=sharing.ChunkQueue.empty(b, h))

    def demonstrations(key: jax.Array, steps: int):
        """Stage I data: the expert alone, `steps` lockstep steps, as a [T, B] transition set."""
        carry = init_carry(installer, benv, key)
        _, rec = expert_rollout(installer, benv, carry, steps)
        keys = ("obs", "action", "reward", "terminated", "truncated", "next_obs")
        trans = {k: rec[k] for k in keys}
        trans["intervened"] = jnp.zeros_like(rec["terminated"])  # demos are not takeovers
        return {"transitions": trans, "success": rec["success"]}

    def collect(agent, buffer, collector: Collector, key: jax.Array, steps: int, share_on):
        """`steps` lockstep control steps: the agent's chunks, the installer's takeovers, inserts.

        `share_on` is traced (not static), so warm-up and online epochs share one program."""
        share = collector.share.replace(
            enabled=jnp.broadcast_to(share_on, collector.share.enabled.shape)
        )

        def body(carry, key):
            buf, ss, queue = carry
            fresh = agent.sample_actions(ss.env.obs, key).reshape(-1, h, ACTION_DIM)
            # an interrupted chunk is dropped: the agent re-plans when control comes back
            action, queue, _ = sharing.next_chunk_action(queue, fresh, ss.agent_must_replan)
            ss, out = control.step(ss, action)
            trans = out["transition"]
            # the executed (installer's, where it drove) action is what is stored
            buf = replay.insert(buf, trans)
            rec = {
                "done": out["done"],
                "success": trans["terminated"] & (trans["reward"] > 0),
                "reward": trans["reward"],
                "intervened": trans["intervened"],
                "diverged": ss.env.info["diverged"],
                **out["metrics"],
            }
            return (buf, ss, queue), rec

        keys = jax.random.split(key, steps)
        (buffer, share, queue), out = jax.lax.scan(body, (buffer, share, collector.queue), keys)
        return buffer, Collector(share=share, queue=queue), out

    def update(agent, offline, online, key: jax.Array, n: int, pretrain: bool):
        """`n` gradient steps: demos only (Stage I) or 50/50 offline/online (Stage III)."""

        def body(agent, key):
            if pretrain:
                batch = replay.sample_chunks(offline, key, batch_size, h, gamma)
                step = agent.pretrain if hasattr(agent, "pretrain") else agent.update
            else:
                batch = replay.sample_mixed(offline, online, key, batch_size, h, gamma)
                step = agent.update
            agent, info = step(batch)
            return agent, info

        agent, infos = jax.lax.scan(body, agent, jax.random.split(key, n))
        return agent, jax.tree.map(jnp.mean, infos)

    eval_env = BatchEnv(env, cfg.train.eval_episodes)

    def evaluate(agent, key: jax.Array):
        """Held-out episodes, one per world, no auto-reset; the agent alone (no installer)."""
        key_reset, key_act = jax.random.split(key)
        state = eval_env.reset(key_reset)
        n = eval_env.num_envs

        def cond(carry):
            state, finished, *_ = carry
            return ~jnp.all(finished) & (state.info["step"].max() < cfg.env.horizon)

        def body(carry):
            state, finished, success, steps, chunk, index, key = carry
            key, key_a = jax.random.split(key)
            need = index >= h
            chunk = jnp.where(need[:, None], agent.sample_actions(state.obs, key_a), chunk)
            index = jnp.where(need, 0, index)
            action = chunk.reshape(-1, h, ACTION_DIM)[jnp.arange(n), index]
            nxt = eval_env._batched(env.step, state, action)  # no auto-reset here
            # finished worlds are frozen where they ended (Warp's shared buffers: scratch)
            nxt = jax.tree.map(
                lambda a, b: (
                    jnp.where(finished.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
                    if a.ndim and a.shape[0] == n
                    else b
                ),
                state,
                nxt,
            )
            success = success | (~finished & (nxt.info["success"] > 0))
            steps = steps + (~finished).astype(jnp.int32)
            finished = finished | (nxt.done > 0)
            return nxt, finished, success, steps, chunk, index + 1, key

        init = (
            state,
            jnp.zeros(n, bool),
            jnp.zeros(n, bool),
            jnp.zeros(n, jnp.int32),
            jnp.zeros((n, h * ACTION_DIM)),
            jnp.full((n,), h, jnp.int32),
            key_act,
        )
        state, _finished, success, steps, *_ = jax.lax.while_loop(cond, body, init)
        return {
            "success": success,
            "steps": steps,
            "metrics": state.metrics,
            "info": {k: state.info[k] for k in ("terminated", "truncated", "diverged")},
        }

    return dict(
        env=env,
        batch_env=benv,
        installer=installer,
        horizon=h,
        gamma=gamma,
        init=jax.jit(init),
        demonstrations=jax.jit(demonstrations, static_argnums=1),
        collect=jax.jit(collect, static_argnums=4),
        update=jax.jit(update, static_argnums=(4, 5)),
        evaluate=jax.jit(evaluate),
    )


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def demos_to_buffer(demo_out: dict, capacity: int | None = None):
    """Stage I transitions ([T, B] leaves) into an offline replay buffer."""
    trans = demo_out["transitions"]
    t, b = np.shape(trans["reward"])
    buf = replay.init(jax.tree.map(lambda x: x[0], trans), capacity or t * b)
    return replay.insert_sequence(buf, trans)


def run(cfg: config_lib.Config, logger: RunLogger) -> dict[str, Any]:
    """Runs the protocol for `cfg`; returns the final evaluation."""
    phases = make_train(cfg)
    tc = cfg.train
    b = phases["batch_env"].num_envs
    key = jax.random.key(tc.seed)
    key_init, key_demo, key_train = jax.random.split(key, 3)
    eval_key = jax.random.key(tc.eval_seed)

    agent, online, collector = phases["init"](key_init)
    env_steps = 0

    def evaluate(tag: str) -> dict:
        t0 = time.perf_counter()
        out = jax.device_get(phases["evaluate"](agent, eval_key))
        n = len(out["success"])
        k = int(out["success"].sum())
        lo, hi = wilson_interval(k, n)
        seated_steps = out["steps"][out["success"]]
        row = {
            "eval/success_rate": k / n,
            "eval/success_ci_low": lo,
            "eval/success_ci_high": hi,
            "eval/episodes": n,
            "eval/time_to_seat_s": float(np.median(seated_steps) * cfg.env.control_dt)
            if k
            else float("nan"),
            "time/eval_s": time.perf_counter() - t0,
        }
        logger.log(env_steps, row, stage=tag)
        return row

    # ---------------------------------------------------------------- Stage I
    t0 = time.perf_counter()
    demo_steps = math.ceil(tc.num_demos / b) * cfg.env.horizon
    demo_out = jax.device_get(phases["demonstrations"](key_demo, demo_steps))
    offline = demos_to_buffer(demo_out)
    n_demo = int(demo_out["transitions"]["terminated"].sum())
    logger.log(
        0,
        {
            "train/demo_episodes_seated": n_demo,
            "train/demo_transitions": int(np.size(demo_out["transitions"]["reward"])),
            "time/demos_s": time.perf_counter() - t0,
        },
        stage="demos",
    )
    key_train, key_bc = jax.random.split(key_train)
    if tc.bc_steps:
        t0 = time.perf_counter()
        agent, info = phases["update"](agent, offline, online, key_bc, tc.bc_steps, True)
        logger.log(0, {**jax.device_get(info), "time/bc_s": time.perf_counter() - t0}, stage="bc")
    final = evaluate("after_bc")
    if not cfg.method["online"]:
        return final

    # ---------------------------------------------------------------- Stage II (no updates)
    warm_epochs = math.ceil(tc.warmup_steps / (b * tc.steps_per_epoch))
    for _ in range(warm_epochs):
        key_train, key_c = jax.random.split(key_train)
        online, collector, out = phases["collect"](
            agent, online, collector, key_c, tc.steps_per_epoch, jnp.asarray(False)
        )
        env_steps += b * tc.steps_per_epoch
        logger.log_collect(env_steps, jax.device_get(out), cfg.env.control_dt, stage="warmup",
                           extra={"train/gradient_steps": int(agent.step)})

    # ---------------------------------------------------------------- Stage III
    epochs = math.ceil(tc.online_steps / (b * tc.steps_per_epoch))
    for epoch in range(1, epochs + 1):
        t0 = time.perf_counter()
        key_train, key_c, key_u = jax.random.split(key_train, 3)
        online, collector, out = phases["collect"](
            agent,
            online,
            collector,
            key_c,
            tc.steps_per_epoch,
            jnp.asarray(cfg.method["interventions"]),
        )
        agent, info = phases["update"](agent, offline, online, key_u, tc.updates_per_epoch, False)
        env_steps += b * tc.steps_per_epoch
        info = jax.device_get(info)
        info["train/gradient_steps"] = int(agent.step)
        info["time/env_steps_per_s"] = b * tc.steps_per_epoch / (time.perf_counter() - t0)
        logger.log_collect(
            env_steps,
            jax.device_get(out),
            cfg.env.control_dt,
            stage="online",
            extra=info,
            progress=(epoch, epochs),
        )
        if tc.eval_every and epoch % tc.eval_every == 0 and epoch < epochs:
            evaluate("online")
    return evaluate("final")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--config", default=None, help="YAML config (default: configs/default.yaml)")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="overrides, e.g. --set agent.alpha=30 env.num_envs=4096",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in ~/.cache/iil_jax (re-runs start faster)",
    )
    args = p.parse_args(argv)
    if not args.no_compile_cache:
        # MJX programs take tens of seconds to compile on CPU; the persistent cache makes a
        # second run with the same shapes start in seconds
        jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache/iil_jax/xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        cfg = config_lib.load_config(args.config or DEFAULT_CONFIG, args.set)
    except config_lib.ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(cfg.train.run_dir) / f"{cfg.train.method}-seed{cfg.train.seed}-{stamp}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config_lib.to_dict(cfg), sort_keys=False))
    logger = RunLogger(run_dir)
    logger.console(
        f"run dir: {run_dir}  |  method {cfg.train.method}  |  "
        f"{cfg.env.num_envs} worlds on {jax.default_backend()}"
    )
    final = run(cfg, logger)
    logger.close()
    (run_dir / "final_eval.json").write_text(json.dumps(final, indent=1))
    logger.console(
        f"final held-out success {final['eval/success_rate']:.1%} "
        f"(95% CI {final['eval/success_ci_low']:.1%}-{final['eval/success_ci_high']:.1%}, "
        f"{final['eval/episodes']} episodes)  ->  {run_dir}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
