"""`python -m iil_jax.train`: the three-stage installer-in-the-loop protocol (paper Sec. 3.2).

    Stage I    the scripted installer demonstrates; the agent is behaviour-cloned on the demos
    Stage II   non-updating warm-up: the agent acts, the online buffer fills, no gradient step
    Stage III  online learning with control sharing, 50/50 offline/online batches

Every phase is one jitted program: Stage I (demonstrations into the offline buffer), a scanned
collection epoch (batched envs, the agent's chunk execution, the installer), a scanned block of
updates, a batched evaluation. The Python loop below only logs, evaluates and checkpoints.
With several seeds every phase is vmapped over a leading seed axis of the whole training state.

    python -m iil_jax.train                                # small CPU default (configs/default)
    python -m iil_jax.train --config configs/qc_fql.yaml --set env.num_envs=4096
    python -m iil_jax.train --seeds 0,1,2,3,4              # five seeds in one program
    python -m iil_jax.train --resume runs/qc_fql-seed0-... # continue from the last checkpoint
    python -m iil_jax.train ... --walltime-min 50          # checkpoint and exit (a job limit)
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import math
import sys
import time
import types
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from flax import struct

from iil_jax import checkpoint, evaluation, resources
from iil_jax import config as config_lib
from iil_jax.agents import FlowBCAgent, QCFQLAgent, SACAgent
from iil_jax.data import replay
from iil_jax.envs import ACTION_DIM, BatchEnv, InitialCondition, WindowInsertionEnv
from iil_jax.installer import predicates, sharing
from iil_jax.installer.expert import Installer
from iil_jax.installer.predicates import HUMAN_AIM
from iil_jax.installer.rollouts import expert_rollout, init_carry
from iil_jax.outputs import RunLogger

DEFAULT_CONFIG = resources.config_path("default")  # packaged: found from any directory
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


@struct.dataclass
class RunState:
    """Everything but the agent that a resumed run needs: buffers and the collector."""

    offline: replay.ReplayBuffer
    online: replay.ReplayBuffer
    collector: Collector


def _pure_phases(cfg: config_lib.Config) -> types.SimpleNamespace:
    """The protocol's phases as pure functions of one seed (jitted/vmapped by `make_train`)."""
    env = WindowInsertionEnv(cfg.env)
    benv = BatchEnv(env)
    installer = Installer.make(env, cfg.installer)
    # Stage I's expert aims like a person unless told otherwise; takeovers use cfg.installer
    demo_cfg = cfg.installer
    if cfg.train.demo_aim == "human":
        demo_cfg = dataclasses.replace(demo_cfg, **HUMAN_AIM)
    demonstrator = Installer.make(env, demo_cfg)
    h = chunk_horizon(cfg)
    gamma = discount(cfg)
    batch_size = (cfg.agent.policy if hasattr(cfg.agent, "policy") else cfg.agent).batch_size
    control = sharing.ControlSharing(installer, benv)
    agent_cls = AGENTS[cfg.method["agent"]]
    b = benv.num_envs
    # Stage I keeps num_demos episodes, as the paper's installer gives: a few demo worlds run
    # long enough for each to finish its share (an episode lasts at most a horizon), and
    # replay.from_episodes keeps their first episodes, not every restart after a seat
    demo_env = BatchEnv(env, min(b, cfg.train.num_demos))
    demo_steps = math.ceil(cfg.train.num_demos / demo_env.num_envs) * cfg.env.horizon

    def init(key: jax.Array):
        """-> (agent, online buffer, collector) for one seed."""
        key_share, key_agent = jax.random.split(key)
        # the installer watches from the start; it may take over only in Stage III epochs of
        # methods with interventions (`collect`'s `share_on`)
        share = control.reset(key_share, enabled=jnp.zeros((b,), bool))
        agent = agent_cls.create(key_agent, share.env.obs, ACTION_DIM, cfg.agent)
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

    def stage_one(key: jax.Array):
        """Stage I data: the expert alone for `demo_steps` lockstep steps -> offline buffer."""
        carry = init_carry(demonstrator, demo_env, key)
        _, rec = expert_rollout(demonstrator, demo_env, carry, demo_steps)
        keys = ("obs", "action", "reward", "terminated", "truncated", "next_obs")
        trans = {k: rec[k] for k in keys}
        trans["intervened"] = jnp.zeros_like(rec["terminated"])  # demos are not takeovers
        # a diverged demo world's last step is never bootstrapped from, as online
        offline, keep = replay.from_episodes(trans, cfg.train.num_demos, ~rec["diverged"])
        ended = keep & ((rec["terminated"] > 0) | (rec["truncated"] > 0))
        stats = {
            "train/demo_episodes_seated": jnp.sum(keep & (rec["success"] > 0)),
            "train/demo_episodes": jnp.sum(ended),
            "train/demo_transitions": offline.size,
        }
        return offline, stats

    def collect(agent, buffer, collector: Collector, key: jax.Array, steps: int, share_on, active):
        """`active` (<= `steps`) lockstep control steps: the agent's chunks, the installer's
        takeovers, inserts. Records are (steps, B); those past `active` are zeros.

        `share_on` and `active` are traced (not static), so warm-up epochs (the last one cut
        short) and online epochs share one program."""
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
            # the executed (installer's, where it drove) action is what is stored; a diverged
            # step keeps its row but never serves as a TD target (its successor is invalid)
            buf = replay.insert(buf, trans, next_valid=ss.env.info["diverged"] == 0)
            rec = {
                "done": out["done"],
                "success": trans["terminated"] & (trans["reward"] > 0),
                "reward": trans["reward"],
                "intervened": trans["intervened"],
                "diverged": ss.env.info["diverged"],
                **out["metrics"],
            }
            if "env/render_full" in ss.env.metrics:  # pixels: 1 where culling could not apply
                rec["env/render_full"] = ss.env.metrics["env/render_full"]
            return (buf, ss, queue), rec

        def maybe(carry, x):
            i, key = x
            # a real branch (skipped work) for one seed; a select under the seed vmap
            skip = lambda c, k: (c, jax.tree.map(jnp.zeros_like, jax.eval_shape(body, c, k)[1]))
            return jax.lax.cond(i < active, body, skip, carry, key)

        xs = (jnp.arange(steps), jax.random.split(key, steps))
        (buffer, share, queue), out = jax.lax.scan(maybe, (buffer, share, collector.queue), xs)
        return buffer, Collector(share=share, queue=queue), out

    def update(
        agent, offline, online, key: jax.Array, n: int, pretrain: bool, critic_only: bool = False
    ):
        """`n` gradient steps: demos only (Stage I) or 50/50 offline/online (Stage III; with
        `critic_only`, a critic warm-up in Stage II)."""

        def body(agent, key):
            if pretrain:
                batch = replay.sample_chunks(offline, key, batch_size, h, gamma)
                step = agent.pretrain if hasattr(agent, "pretrain") else agent.update
            else:
                batch = replay.sample_mixed(
                    offline, online, key, batch_size, h, gamma, cfg.train.interventions_offline
                )
                step = functools.partial(agent.update, critic_only=critic_only)
            agent, info = step(batch)
            return agent, info

        agent, infos = jax.lax.scan(body, agent, jax.random.split(key, n))
        return agent, jax.tree.map(jnp.mean, infos)

    eval_env = BatchEnv.sized(env, cfg.train.eval_episodes)

    def evaluate(agent, key: jax.Array, init: InitialCondition | None = None):
        """Held-out episodes, one per world, no auto-reset; the agent alone (no installer).

        `init` pins the starts: one `InitialCondition` for every episode, or a batched one
        (leaves with a leading `eval_episodes` axis); by default each episode draws the scene's
        randomisation from `key`. Returns, leaves ``[n]``: success, steps, metrics (the final
        env metrics), info (terminated, truncated, diverged), hazard_steps (per hazard of
        `predicates.hazards`, steps on which it occurred) and peak_force (N, over the episode).
        """
        key_reset, key_act = jax.random.split(key)
        n = eval_env.num_envs
        if init is not None and jnp.ndim(init.friction) == 1:
            init = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), init)
        state = eval_env.reset(key_reset, init)

        def cond(carry):
            state, finished, *_ = carry
            return ~jnp.all(finished) & (state.info["step"].max() < cfg.env.horizon)

        def body(carry):
            state, finished, success, steps, chunk, index, hazard, peak, key = carry
            key, key_a = jax.random.split(key)
            need = index >= h
            chunk = jnp.where(need[:, None], agent.sample_actions(state.obs, key_a), chunk)
            index = jnp.where(need, 0, index)
            action = chunk.reshape(-1, h, ACTION_DIM)[jnp.arange(n), index]
            nxt = eval_env.step_worlds(state, action)  # no auto-reset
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
            live = ~finished
            events = predicates.hazards(cfg.installer, nxt.metrics, state.info["attached"])
            hazard = {k: hazard[k] + (live & events[k]).astype(jnp.int32) for k in hazard}
            peak = jnp.where(live, jnp.maximum(peak, nxt.metrics["env/max_contact_force"]), peak)
            success = success | (live & (nxt.info["success"] > 0))
            steps = steps + live.astype(jnp.int32)
            finished = finished | (nxt.done > 0)
            return nxt, finished, success, steps, chunk, index + 1, hazard, peak, key

        init_carry_ = (
            state,
            jnp.zeros(n, bool),
            jnp.zeros(n, bool),
            jnp.zeros(n, jnp.int32),
            jnp.zeros((n, h * ACTION_DIM)),
            jnp.full((n,), h, jnp.int32),
            {k: jnp.zeros(n, jnp.int32) for k in predicates.HAZARDS},
            state.metrics["env/max_contact_force"],
            key_act,
        )
        state, _, success, steps, _, _, hazard, peak, _ = jax.lax.while_loop(
            cond, body, init_carry_
        )
        return {
            "success": success,
            "steps": steps,
            "metrics": state.metrics,
            "info": {k: state.info[k] for k in ("terminated", "truncated", "diverged")},
            "hazard_steps": hazard,
            "peak_force": peak,
        }

    return types.SimpleNamespace(
        env=env,
        batch_env=benv,
        installer=installer,
        horizon=h,
        gamma=gamma,
        demo_steps=demo_steps,
        init=init,
        stage_one=stage_one,
        collect=collect,
        update=update,
        evaluate=evaluate,
    )


@functools.lru_cache(maxsize=4)
def make_train(cfg: config_lib.Config, num_seeds: int = 1) -> types.SimpleNamespace:
    """The jitted phases for one config (cached: a resumed or repeated run compiles nothing new).

    With `num_seeds > 1` every argument but the static ones and the evaluation key carries a
    leading seed axis: the whole training state is vmapped, so S seeds train in one program."""
    if num_seeds > 1 and cfg.env.impl == "warp":
        # Warp keeps contact buffers shared by all worlds of one model; a vmapped seed axis over
        # them is not supported by MJX
        raise config_lib.ConfigError(
            "--seeds with env.impl='warp' is not supported (Warp's contact buffers cannot be "
            "vmapped); use env.impl=jax or one seed per run"
        )
    if num_seeds > 1 and cfg.env.render_cull:
        # under the seed vmap the renderer's batch-wide cond would run both of its sides
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, render_cull=False))
    p = _pure_phases(cfg)
    phases = types.SimpleNamespace(**vars(p))
    if num_seeds == 1:
        phases.init = jax.jit(p.init)
        phases.stage_one = jax.jit(p.stage_one)
        # the online buffer and the collector are donated: a collection epoch updates them in
        # place instead of holding two copies (the buffer can be tens of GB with pixels)
        phases.collect = jax.jit(p.collect, static_argnums=4, donate_argnums=(1, 2))
        phases.update = jax.jit(p.update, static_argnums=(4, 5, 6))
        phases.evaluate = jax.jit(p.evaluate)
    else:
        phases.init = jax.jit(jax.vmap(p.init))
        phases.stage_one = jax.jit(jax.vmap(p.stage_one))
        phases.collect = jax.jit(
            jax.vmap(p.collect, in_axes=(0, 0, 0, 0, None, None, None)),
            static_argnums=4,
            donate_argnums=(1, 2),
        )
        phases.update = jax.jit(
            jax.vmap(p.update, in_axes=(0, 0, 0, 0, None, None, None)), static_argnums=(4, 5, 6)
        )
        # every seed is judged on the same held-out episodes (and pinned starts, if given)
        evaluate = jax.vmap(p.evaluate, in_axes=(0, None, None))
        phases.evaluate = jax.jit(lambda agent, key, init=None: evaluate(agent, key, init))
    phases.num_seeds = num_seeds
    return phases


def seed_keys(seeds: tuple[int, ...]) -> jax.Array:
    """One root key per seed: a scalar key for one seed, stacked `[S]` keys for a sweep."""
    keys = [jax.random.key(s) for s in seeds]
    return keys[0] if len(keys) == 1 else jnp.stack(keys)


def _split(keys: jax.Array, n: int) -> tuple[jax.Array, ...]:
    """`jax.random.split` over an optional leading seed axis -> n keys (each `[S]` or scalar)."""
    if keys.ndim == 0:
        return tuple(jax.random.split(keys, n))
    out = jax.vmap(lambda k: jax.random.split(k, n))(keys)
    return tuple(out[:, i] for i in range(n))


def _fold(keys: jax.Array, i: int) -> jax.Array:
    return (
        jax.random.fold_in(keys, i)
        if keys.ndim == 0
        else jax.vmap(jax.random.fold_in, (0, None))(keys, i)
    )


@functools.lru_cache(maxsize=4)
def abstract_train_state(cfg: config_lib.Config, num_seeds: int = 1) -> tuple[Any, RunState]:
    """Shapes and dtypes of (agent, RunState) for `cfg`, without running anything."""
    p = _pure_phases(cfg)

    def build(key):
        agent, online, collector = p.init(key)
        offline, _ = p.stage_one(key)
        return agent, RunState(offline=offline, online=online, collector=collector)

    if num_seeds > 1:
        build = jax.vmap(build)
    return jax.eval_shape(build, seed_keys(tuple(range(num_seeds))))


def _seed_slice(tree: Any, i: int, num_seeds: int) -> Any:
    return tree if num_seeds == 1 else jax.tree.map(lambda x: x[i], tree)


def epochs_of(cfg: config_lib.Config) -> tuple[int, int]:
    """(warm-up epochs, online epochs) of the protocol; 0 online epochs for offline methods."""
    tc, b = cfg.train, cfg.env.num_envs
    if not cfg.method["online"]:
        return 0, 0
    warm = math.ceil(warmup_control_steps(cfg) / tc.steps_per_epoch)
    return warm, math.ceil(tc.online_steps / (b * tc.steps_per_epoch))


def warmup_control_steps(cfg: config_lib.Config) -> int:
    """Stage II's length in control steps of every world: `train.warmup_steps` env steps over
    all worlds, rounded up to whole lockstep steps (2,000 at 1,024 worlds: 2 steps, 2,048)."""
    return math.ceil(cfg.train.warmup_steps / cfg.env.num_envs)


def epoch_control_steps(cfg: config_lib.Config, epoch: int) -> int:
    """Control steps of every world in epoch `epoch` (1-based): `steps_per_epoch`, but the
    last warm-up epoch ends where Stage II's count does."""
    warm_epochs, _ = epochs_of(cfg)
    if epoch < warm_epochs or epoch > warm_epochs:
        return cfg.train.steps_per_epoch
    return warmup_control_steps(cfg) - (warm_epochs - 1) * cfg.train.steps_per_epoch


def device_memory() -> dict[str, float]:
    """Peak and current memory of the first accelerator (GiB); empty where the backend keeps no
    statistics (CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    gib = 1024.0**3
    out = {}
    if "peak_bytes_in_use" in stats:
        out["system/device_peak_gib"] = stats["peak_bytes_in_use"] / gib
    if "bytes_in_use" in stats:
        out["system/device_in_use_gib"] = stats["bytes_in_use"] / gib
    return out


def run(
    cfg: config_lib.Config,
    logger: RunLogger,
    seeds: tuple[int, ...] | None = None,
    resume: bool = False,
    walltime_s: float = 0.0,
) -> list[dict[str, Any]] | None:
    """Runs the protocol for `cfg` (and each seed); returns each seed's final evaluation row.

    With `resume`, continues from the last checkpoint in `logger.run_dir`. With `walltime_s`,
    this process checkpoints and returns None once that many seconds have passed (a scheduler's
    job limit, unlike `train.time_limit_min`, which bounds the whole run across resumes)."""
    t_start = time.perf_counter()
    seeds = tuple(seeds or (cfg.train.seed,))
    s = len(seeds)
    phases = make_train(cfg, s)
    tc = cfg.train
    b = phases.batch_env.num_envs
    full_depth = float(phases.installer.geom.full_depth)
    key_init, key_demo, key_train = _split(seed_keys(seeds), 3)
    eval_key = jax.random.key(tc.eval_seed)
    warm_epochs, online_epochs = epochs_of(cfg)
    total = warm_epochs + online_epochs
    mngr = checkpoint.manager(Path(logger.run_dir) / checkpoint.CHECKPOINT_DIR)

    def evaluate(agent, env_steps: int, tag: str) -> list[dict]:
        t0 = time.perf_counter()
        out = jax.device_get(phases.evaluate(agent, eval_key))
        rows = []
        for i, seed in enumerate(seeds):
            row = evaluation.summarise(_seed_slice(out, i, s), full_depth, cfg.env.control_dt)
            row["time/eval_s"] = time.perf_counter() - t0
            logger.log(env_steps, row, stage=tag, seed=seed)
            rows.append(row)
        return rows

    def save(agent, state: RunState, epoch: int, env_steps: int) -> None:
        if not tc.checkpoint_buffer:
            state = state.replace(online=None)
        meta = {
            "config": config_lib.to_dict(cfg),
            "seeds": list(seeds),
            "env_steps": env_steps,
            "logger": logger.state_dict(),
        }
        checkpoint.save(mngr, epoch, agent, state, meta)

    if resume:
        abstract_agent, abstract_state = abstract_train_state(cfg, s)
        if not tc.checkpoint_buffer:
            abstract_state = abstract_state.replace(online=None)
        agent, state, meta = checkpoint.restore(logger.run_dir, abstract_agent, abstract_state)
        if meta["seeds"] != list(seeds):
            raise checkpoint.CheckpointError(
                f"{logger.run_dir}: checkpoint holds seeds {meta['seeds']}, asked for {list(seeds)}"
            )
        if state.online is None:  # saved without its online buffer: start a fresh one
            _, online, _ = phases.init(key_init)
            state = state.replace(online=online)
        start, env_steps = meta["epoch"], meta["env_steps"]
        logger.load_state_dict(meta["logger"])
        logger.console(f"resumed from checkpoint {start} ({env_steps:,d} env steps)")
    else:
        # ------------------------------------------------------------ Stage I
        t0 = time.perf_counter()
        agent, online, collector = phases.init(key_init)
        offline, stats = phases.stage_one(key_demo)
        stats = jax.device_get(stats)
        for i, seed in enumerate(seeds):
            row = {**_seed_slice(stats, i, s), "time/demos_s": time.perf_counter() - t0}
            logger.log(0, row, stage="demos", seed=seed)
        state = RunState(offline=offline, online=online, collector=collector)
        if tc.bc_steps:
            t0 = time.perf_counter()
            agent, info = phases.update(
                agent, offline, online, _split(key_train, 2)[1], tc.bc_steps, True, False
            )
            info = jax.device_get(info)
            for i, seed in enumerate(seeds):
                row = {**_seed_slice(info, i, s), "time/bc_s": time.perf_counter() - t0}
                row["train/gradient_steps"] = int(np.asarray(_seed_slice(agent.step, i, s)))
                logger.log(0, row, stage="bc", seed=seed)
        start, env_steps = 0, 0
        if total:
            evaluate(agent, 0, "after_bc")
        save(agent, state, 0, 0)

    # ---------------------------------------------------------------- Stages II and III
    # epoch e's keys are folded from the seed's training key, so a resumed run draws exactly
    # the keys the uninterrupted one would have
    for epoch in range(start + 1, total + 1):
        t0 = time.perf_counter()
        key_c, key_u = _split(_fold(key_train, epoch), 2)
        warm = epoch <= warm_epochs
        share_on = jnp.asarray(cfg.method["interventions"] and not warm)
        active = epoch_control_steps(cfg, epoch)
        online, collector, out = phases.collect(
            agent,
            state.online,
            state.collector,
            key_c,
            tc.steps_per_epoch,
            share_on,
            jnp.asarray(active, jnp.int32),
        )
        state = state.replace(online=online, collector=collector)
        # a sync per epoch (one dispatch latency, against seconds of work) splits its time
        jax.block_until_ready(state.online)
        t_collect = time.perf_counter() - t0
        info = {}
        critic_warmup = warm and tc.warmup_updates == "critic"
        if not warm or critic_warmup:  # Stage II takes no gradient step, or critic steps only
            agent, info = phases.update(
                agent, state.offline, state.online, key_u, tc.updates_per_epoch, False,
                critic_warmup,
            )  # fmt: skip
        env_steps += b * active
        out, info = jax.device_get((out, info))
        out = jax.tree.map(lambda x, n=active: x[:n], out)  # the steps this epoch took
        rate = b * active / (time.perf_counter() - t0)
        t_update = time.perf_counter() - t0 - t_collect  # with the metrics' transfer
        memory = device_memory()
        rows = []
        for i, seed in enumerate(seeds):
            extra = dict(_seed_slice(info, i, s))
            extra["train/gradient_steps"] = int(np.asarray(_seed_slice(agent.step, i, s)))
            extra["time/env_steps_per_s"] = rate
            extra["time/collect_s"] = t_collect  # compilation included on the first epochs
            extra["time/update_s"] = t_update
            extra.update(memory)
            rows.append(
                logger.log_collect(
                    env_steps,
                    _seed_slice(out, i, s),
                    cfg.env.control_dt,
                    stage="warmup" if warm else "online",
                    extra=extra,
                    seed=seed,
                )
            )
        logger.progress("warmup" if warm else "online", epoch, total, env_steps, rows)
        online_epoch = epoch - warm_epochs
        if not warm and tc.eval_every and online_epoch % tc.eval_every == 0 and epoch < total:
            evaluate(agent, env_steps, "online")
        out_of_time = bool(tc.time_limit_min) and logger.elapsed_s > 60 * tc.time_limit_min
        out_of_walltime = bool(walltime_s) and time.perf_counter() - t_start > walltime_s
        if (
            epoch == total
            or out_of_time
            or out_of_walltime
            or (tc.checkpoint_every and epoch % tc.checkpoint_every == 0)
        ):
            save(agent, state, epoch, env_steps)
        if out_of_walltime and not out_of_time and epoch < total:
            logger.console(
                f"walltime reached after epoch {epoch}: checkpointed; continue with "
                f"--resume {logger.run_dir}"
            )
            return None
        if out_of_time:
            logger.console(f"time limit of {tc.time_limit_min} min reached after epoch {epoch}")
            break
    return evaluate(agent, env_steps, "final")


EXIT_RESUME = 3  # exit status of a run stopped by --walltime-min (continue with --resume)


def parse_seeds(text: str | None) -> tuple[int, ...] | None:
    """'0,1,2' or '0-4' -> (0, 1, 2) / (0, 1, 2, 3, 4)."""
    if text is None:
        return None
    try:
        if "-" in text and "," not in text:
            lo, hi = (int(v) for v in text.split("-"))
            seeds = tuple(range(lo, hi + 1))
        else:
            seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as e:
        raise config_lib.ConfigError(f"--seeds {text!r}: expected e.g. 0,1,2 or 0-4") from e
    if not seeds or len(set(seeds)) != len(seeds):
        raise config_lib.ConfigError(f"--seeds {text!r}: need distinct seeds")
    return seeds


def parser() -> argparse.ArgumentParser:
    """The command line of `python -m iil_jax.train`."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--config",
        default=None,
        help="YAML config file, or a packaged config's name "
        f"({', '.join(resources.config_names())}; default: default)",
    )
    p.add_argument(
        "--set",
        nargs="*",
        action="extend",  # a repeated --set adds to the earlier ones
        default=[],
        metavar="KEY=VALUE",
        help="overrides, e.g. --set agent.alpha=30 env.num_envs=4096",
    )
    p.add_argument("--seeds", default=None, help="train several seeds at once, e.g. 0,1,2 or 0-4")
    p.add_argument(
        "--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint"
    )
    p.add_argument(
        "--walltime-min",
        type=float,
        default=0.0,
        metavar="MIN",
        help="checkpoint and exit with status 3 after the first epoch past MIN minutes of this "
        "process (a job time limit); continue with --resume",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in ~/.cache/iil_jax (re-runs start faster)",
    )
    return p


def physics_line(impl: str) -> str:
    """The log line that says which physics backend and device a run uses, and what else the
    machine offers (Warp needs warp-lang and an NVIDIA GPU)."""
    from mujoco.mjx import warp as mjx_warp  # mjx's own record of whether Warp loaded

    device = jax.devices()[0]
    on = "cpu" if device.platform == "cpu" else f"{device.platform} ({device.device_kind})"
    nvidia = device.platform == "gpu" and "nvidia" in device.device_kind.lower()
    warp_loads = bool(mjx_warp.WARP_INSTALLED) and mjx_warp.mujoco_warp is not None
    line = f"physics: impl={impl} on {on}"
    if impl == "warp":
        if nvidia:
            return line
        return f"{line} (MuJoCo Warp is meant for NVIDIA GPUs; env.impl=jax runs anywhere)"
    if nvidia and warp_loads:
        return f"{line} (--set env.impl=warp is several times faster on this GPU)"
    if nvidia:
        return f"{line} (install .[warp] for impl=warp, several times faster on this GPU)"
    if warp_loads:
        return f"{line} (impl=warp needs an NVIDIA GPU)"
    return f"{line} (install .[warp] and use an NVIDIA GPU for impl=warp)"


def main(argv: list[str] | None = None) -> int:
    t_start = time.perf_counter()
    p = parser()
    args = p.parse_args(argv)
    if args.walltime_min < 0:
        p.error(f"--walltime-min must be >= 0, got {args.walltime_min}")
    if not args.no_compile_cache:
        # MJX programs take tens of seconds to compile on CPU; the persistent cache makes a
        # second run with the same shapes start in seconds
        jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache/iil_jax/xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        if args.resume:
            if args.config or args.set or args.seeds:
                raise config_lib.ConfigError(
                    "--resume continues a run with its saved config and seeds; drop --config, "
                    "--set and --seeds"
                )
            # the run directory, also when given its checkpoints/ or one step's directory
            root, step = checkpoint.locate(args.resume)
            run_dir = root.parent
            meta = checkpoint.read_meta(run_dir)
            if step is not None and step != meta["epoch"]:
                raise config_lib.ConfigError(
                    f"--resume {args.resume}: a run resumes from its last checkpoint "
                    f"({meta['epoch']}), not checkpoint {step}; give the run directory {run_dir}"
                )
            cfg = config_lib.build_config(meta["config"])
            seeds = tuple(meta["seeds"])
        else:
            config = resources.config_path(args.config) if args.config else DEFAULT_CONFIG
            if not config.is_file():
                raise config_lib.ConfigError(
                    f"--config {args.config}: no such file, nor a packaged config "
                    f"({', '.join(resources.config_names())})"
                )
            cfg = config_lib.load_config(config, args.set)
            seeds = parse_seeds(args.seeds) or (cfg.train.seed,)
            if len(seeds) > 1:
                make_train(cfg, len(seeds))  # rejects what a sweep cannot run, before any output
        if cfg.train.tensorboard and importlib.util.find_spec("tensorboardX") is None:
            raise config_lib.ConfigError(
                "train.tensorboard=true needs tensorboardX: pip install -e '.[tb]'"
            )
    except (config_lib.ConfigError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not args.resume:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        tag = f"seed{seeds[0]}" if len(seeds) == 1 else f"seeds{seeds[0]}-{seeds[-1]}"
        run_dir = Path(cfg.train.run_dir) / f"{cfg.train.method}-{tag}-{stamp}"
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(
            yaml.safe_dump(config_lib.to_dict(cfg), sort_keys=False)
        )
    logger = RunLogger(run_dir, resume=bool(args.resume), tensorboard=cfg.train.tensorboard)
    logger.console(
        f"run dir: {run_dir}  |  method {cfg.train.method}  |  seeds {list(seeds)}  |  "
        f"{cfg.env.num_envs} worlds on {jax.default_backend()}"
    )
    logger.console(physics_line(cfg.env.impl))
    try:
        walltime_s = 60 * args.walltime_min - (time.perf_counter() - t_start)
        finals = run(
            cfg,
            logger,
            seeds,
            resume=bool(args.resume),
            walltime_s=max(walltime_s, 1e-9) if args.walltime_min else 0.0,
        )
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        logger.close()
    if finals is None:  # stopped at --walltime-min, checkpointed: resume needed
        return EXIT_RESUME
    summary = {"seeds": list(seeds), "per_seed": finals}
    if len(finals) > 1:
        rates = np.array([f["eval/success_rate"] for f in finals])
        summary["eval/success_rate_mean"] = float(rates.mean())
        summary["eval/success_rate_std"] = float(rates.std(ddof=1))
    (run_dir / "final_eval.json").write_text(json.dumps({**finals[0], **summary}, indent=1))
    for seed, final in zip(seeds, finals, strict=True):
        logger.console(
            f"seed {seed}: final held-out success {final['eval/success_rate']:.1%} "
            f"(95% CI {final['eval/success_ci_low']:.1%}-{final['eval/success_ci_high']:.1%}, "
            f"{final['eval/episodes']} episodes)"
        )
    logger.console(f"outputs in {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
