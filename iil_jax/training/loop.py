"""The training loop: the jitted phases of one config, and the cadence that drives them.

`compile_phases` wraps the pure phases of `iil_jax.training.phases` in `jax.jit` (vmapped over a
leading seed axis for sweeps): one program per phase. `run` is the Python loop around them: it
keeps the state on the device, and between programs only logs (brax's ``progress_fn`` role is
played by the `RunLogger`), evaluates and checkpoints.

    Stage I    `init`: the demonstrations; then `update` in "bc" mode
    Stage II   `collect` epochs with the installer watching only (and, with
               ``train.warmup_updates=critic``, critic-only updates)
    Stage III  `collect` epochs with control sharing, each followed by an "online" `update`
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax import checkpoint
from iil_jax import config as config_lib
from iil_jax.outputs import RunLogger
from iil_jax.training import evaluator, phases
from iil_jax.training.phases import TrainState


@dataclasses.dataclass(frozen=True, eq=False)
class Phases:
    """The jitted phases of one config for `num_seeds` seeds. With several seeds every array
    of the state has a leading seed axis; the evaluation key and pinned starts are shared."""

    protocol: phases.Protocol
    num_seeds: int
    init: Callable[..., tuple[TrainState, dict]]  # (seed keys, demos) -> (state, demo stats)
    collect: Callable[..., tuple[TrainState, dict]]  # (state, steps, share_on, active)
    update: Callable[[TrainState, int, str], tuple[TrainState, dict]]  # (state, n, mode)
    evaluate: Callable[..., dict]  # (agent, key, init=None) -> per-episode outputs
    empty_online: Callable[[TrainState], Any]  # a fresh online buffer for the state's worlds


@functools.lru_cache(maxsize=4)
def compile_phases(cfg: config_lib.Config, num_seeds: int = 1) -> Phases:
    """The jitted phases for `cfg` (cached: a resumed or repeated run compiles nothing new)."""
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
    p = phases.protocol(cfg)

    # The jitted programs return only what a phase changes, so the buffers it merely reads are
    # never copied; the wrappers below put the state back together.
    def collect(agent, offline, carry, steps, share_on, active):
        online, collector, epoch, key = carry
        state = TrainState(agent, offline, online, collector, epoch, key)
        new, records = phases.collect_epoch(p, state, steps, share_on, active)
        return (new.online, new.collector, new.epoch, new.key), records

    def update(state, n, mode):
        new, info = phases.update_block(p, state, n, mode)
        return new.agent, info

    def empty_online(state):
        return phases.empty_online(p, state.collector.share.env.obs)

    def evaluate(agent, key, init=None):
        return evaluator.evaluate(p, agent, key, init)

    init = functools.partial(phases.init, p)
    if num_seeds > 1:
        # a recorded demo set is shared by the seeds; each seed's state holds it
        init, empty_online = jax.vmap(init, in_axes=(0, None)), jax.vmap(empty_online)
        collect = jax.vmap(collect, in_axes=(0, 0, 0, None, None, None))
        update = jax.vmap(update, in_axes=(0, None, None))
        # every seed is judged on the same held-out episodes (and pinned starts, if given)
        evaluate = jax.vmap(evaluate, in_axes=(0, None, None))
    # the online buffer and the collector are donated: a collection epoch updates them in place
    # instead of holding two copies (the buffer can be tens of GB with pixels)
    collect_jit = jax.jit(collect, static_argnums=3, donate_argnums=2)
    update_jit = jax.jit(update, static_argnums=(1, 2))

    def collect_state(state: TrainState, steps: int, share_on, active):
        carry = (state.online, state.collector, state.epoch, state.key)
        (online, collector, epoch, key), records = collect_jit(
            state.agent, state.offline, carry, steps, share_on, active
        )
        return state.replace(online=online, collector=collector, epoch=epoch, key=key), records

    def update_state(state: TrainState, n: int, mode: str):
        agent, info = update_jit(state, n, mode)
        return state.replace(agent=agent), info

    return Phases(
        protocol=p,
        num_seeds=num_seeds,
        init=jax.jit(init),
        collect=collect_state,
        update=update_state,
        evaluate=jax.jit(evaluate),
        empty_online=jax.jit(empty_online),
    )


# ---------------------------------------------------------------------------------- helpers
def seed_keys(seeds: tuple[int, ...]) -> jax.Array:
    """One root key per seed: a scalar key for one seed, stacked ``[S]`` keys for a sweep."""
    keys = [jax.random.key(s) for s in seeds]
    return keys[0] if len(keys) == 1 else jnp.stack(keys)


def seed_slice(tree: Any, i: int, num_seeds: int) -> Any:
    """Seed `i`'s part of a tree with a leading seed axis (the tree itself for one seed)."""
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
    if epoch != warm_epochs:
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


def abstract_state(cfg: config_lib.Config, num_seeds: int = 1) -> TrainState:
    """Shapes and dtypes of the `TrainState` of `cfg` (``jax.eval_shape``: nothing runs)."""
    p = phases.protocol(cfg)
    init = functools.partial(phases.init, p)
    if num_seeds > 1:
        init = jax.vmap(init, in_axes=(0, None))
    return jax.eval_shape(init, seed_keys(tuple(range(num_seeds))), recorded_demos(cfg))[0]


def recorded_demos(cfg: config_lib.Config) -> tuple[Any, dict] | None:
    """Stage I's recorded demonstrations (`phases.load_demonstrations`) when the config names a
    set (``train.demos_path``), else None (the demonstrator records them in the run)."""
    if not cfg.train.demos_path:
        return None
    return phases.load_demonstrations(phases.protocol(cfg))


# ---------------------------------------------------------------------------------- the loop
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
    ph = compile_phases(cfg, s)
    tc = cfg.train
    b = ph.protocol.num_envs
    eval_key = jax.random.key(tc.eval_seed)
    warm_epochs, online_epochs = epochs_of(cfg)
    total = warm_epochs + online_epochs
    mngr = checkpoint.manager(Path(logger.run_dir) / checkpoint.CHECKPOINT_DIR)

    def evaluate(state: TrainState, env_steps: int, tag: str) -> list[dict]:
        t0 = time.perf_counter()
        out = jax.device_get(ph.evaluate(state.agent, eval_key))
        rows = []
        for i, seed in enumerate(seeds):
            row = evaluator.eval_row(
                seed_slice(out, i, s), ph.protocol.full_depth, cfg.env.control_dt
            )
            row["time/eval_s"] = time.perf_counter() - t0
            logger.log(env_steps, row, stage=tag, seed=seed)
            rows.append(row)
        return rows

    def save(state: TrainState, epoch: int, env_steps: int) -> None:
        if not tc.checkpoint_buffer:
            state = state.replace(online=None)
        meta = {
            "config": config_lib.to_dict(cfg),
            "seeds": list(seeds),
            "env_steps": env_steps,
            "logger": logger.state_dict(),
        }
        checkpoint.save(mngr, epoch, state, meta)

    if resume:
        abstract = abstract_state(cfg, s)
        if not tc.checkpoint_buffer:
            abstract = abstract.replace(online=None)
        state, meta = checkpoint.restore(logger.run_dir, abstract)
        if meta["seeds"] != list(seeds):
            raise checkpoint.CheckpointError(
                f"{logger.run_dir}: checkpoint holds seeds {meta['seeds']}, asked for {list(seeds)}"
            )
        if state.online is None:  # saved without its online buffer: start a fresh one
            state = state.replace(online=ph.empty_online(state))
        start, env_steps = meta["epoch"], meta["env_steps"]
        logger.load_state_dict(meta["logger"])
        logger.console(f"resumed from checkpoint {start} ({env_steps:,d} env steps)")
    else:
        # ------------------------------------------------------------ Stage I
        t0 = time.perf_counter()
        state, stats = ph.init(seed_keys(seeds), recorded_demos(cfg))
        stats = jax.device_get(stats)
        for i, seed in enumerate(seeds):
            row = {**seed_slice(stats, i, s), "time/demos_s": time.perf_counter() - t0}
            logger.log(0, row, stage="demos", seed=seed)
        if tc.bc_steps:
            t0 = time.perf_counter()
            state, info = ph.update(state, tc.bc_steps, "bc")
            info = jax.device_get(info)
            for i, seed in enumerate(seeds):
                row = {**seed_slice(info, i, s), "time/bc_s": time.perf_counter() - t0}
                row["train/gradient_steps"] = int(np.asarray(seed_slice(state.agent.step, i, s)))
                logger.log(0, row, stage="bc", seed=seed)
        start, env_steps = 0, 0
        if total:
            evaluate(state, 0, "after_bc")
        save(state, 0, 0)

    # ---------------------------------------------------------------- Stages II and III
    for epoch in range(start + 1, total + 1):
        t0 = time.perf_counter()
        warm = epoch <= warm_epochs
        share_on = jnp.asarray(cfg.method["interventions"] and not warm)
        active = epoch_control_steps(cfg, epoch)
        state, out = ph.collect(state, tc.steps_per_epoch, share_on, jnp.asarray(active, jnp.int32))
        # a sync per epoch (one dispatch latency, against seconds of work) splits its time
        jax.block_until_ready(state.online)
        t_collect = time.perf_counter() - t0
        info = {}
        critic_warmup = warm and tc.warmup_updates == "critic"
        if not warm or critic_warmup:  # Stage II takes no gradient step, or critic steps only
            mode = "critic" if critic_warmup else "online"
            state, info = ph.update(state, tc.updates_per_epoch, mode)
        env_steps += b * active
        out, info = jax.device_get((out, info))
        out = jax.tree.map(lambda x, n=active: x[:n], out)  # the steps this epoch took
        rate = b * active / (time.perf_counter() - t0)
        t_update = time.perf_counter() - t0 - t_collect  # with the metrics' transfer
        memory = device_memory()
        rows = []
        for i, seed in enumerate(seeds):
            extra = dict(seed_slice(info, i, s))
            extra["train/gradient_steps"] = int(np.asarray(seed_slice(state.agent.step, i, s)))
            extra["time/env_steps_per_s"] = rate
            extra["time/collect_s"] = t_collect  # compilation included on the first epochs
            extra["time/update_s"] = t_update
            extra.update(memory)
            rows.append(
                logger.log_collect(
                    env_steps,
                    seed_slice(out, i, s),
                    cfg.env.control_dt,
                    stage="warmup" if warm else "online",
                    extra=extra,
                    seed=seed,
                )
            )
        logger.progress("warmup" if warm else "online", epoch, total, env_steps, rows)
        online_epoch = epoch - warm_epochs
        if not warm and tc.eval_every and online_epoch % tc.eval_every == 0 and epoch < total:
            evaluate(state, env_steps, "online")
        out_of_time = bool(tc.time_limit_min) and logger.elapsed_s > 60 * tc.time_limit_min
        out_of_walltime = bool(walltime_s) and time.perf_counter() - t_start > walltime_s
        if (
            epoch == total
            or out_of_time
            or out_of_walltime
            or (tc.checkpoint_every and epoch % tc.checkpoint_every == 0)
        ):
            save(state, epoch, env_steps)
        if out_of_walltime and not out_of_time and epoch < total:
            logger.console(
                f"walltime reached after epoch {epoch}: checkpointed; continue with "
                f"--resume {logger.run_dir}"
            )
            return None
        if out_of_time:
            logger.console(f"time limit of {tc.time_limit_min} min reached after epoch {epoch}")
            break
    return evaluate(state, env_steps, "final")
