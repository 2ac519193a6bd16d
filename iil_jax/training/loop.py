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
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax import checkpoint, sharding
from iil_jax import config as config_lib
from iil_jax.agents.base import UPDATE_COMPILER_OPTIONS
from iil_jax.envs import warp_kernels
from iil_jax.envs.mjx_data import shared_leaves
from iil_jax.envs.wrappers import resolve_batch_mode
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
    # (seed keys, demos=None, state=None) -> (name, jax.stages.Lowered) pairs, one at a time:
    # the programs a run calls, lowered for its shapes (`precompile`)
    lower: Callable[..., Iterator[tuple[str, jax.stages.Lowered]]] | None = None
    mesh: Any = None  # the devices the worlds (one seed) or the seeds (a sweep) are split over
    state_specs: Callable[[TrainState], TrainState] | None = None  # where the state lives

    def state_shardings(self, state: TrainState) -> TrainState | None:
        """`NamedSharding`s of a state shaped like `state` (e.g. to restore it onto the mesh);
        None on one device."""
        return None if self.mesh is None else sharding.named(self.mesh, self.state_specs(state))


@functools.lru_cache(maxsize=4)
def compile_phases(cfg: config_lib.Config, num_seeds: int = 1) -> Phases:
    """The jitted phases for `cfg` (cached: a resumed or repeated run compiles nothing new)."""
    mesh, specs, place = _layout(cfg, num_seeds)
    # a sweep's envs fold its seeds' worlds into one batch (`SeedFoldedEnv`)
    p = phases.protocol(cfg, split_worlds=num_seeds == 1, num_seeds=num_seeds)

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

    init = init_own = functools.partial(phases.init, p)  # given demos: recorded, or its own
    demonstrate = functools.partial(phases.demonstrations, p)
    if num_seeds > 1:
        # a recorded demo set is shared by the seeds; each seed's state holds it
        init, init_own = jax.vmap(init, in_axes=(0, None)), jax.vmap(init_own)
        demonstrate = jax.vmap(demonstrate)
        empty_online = jax.vmap(empty_online)
        collect = jax.vmap(collect, in_axes=(0, 0, 0, None, None, None))
        update = jax.vmap(update, in_axes=(0, None, None))
        # every seed is judged on the same held-out episodes (and pinned starts, if given)
        per_seed = jax.vmap(evaluate, in_axes=(0, None, None))
        evaluate = lambda agent, key, init=None: per_seed(agent, key, init)

    # on a mesh every program leaves the state where `specs` puts it, so the next program
    # finds it there and the donated buffers are reused in place
    def init_placed(keys, demos, own):
        state, stats = (init_own if own else init)(keys, demos)
        return place(state, specs), stats

    # Stage I's demonstrations are a program of their own: it depends on the env, the installer
    # and the demo count, not on the method, so the persistent compilation cache serves it to
    # every method of a sweep such as Table 2's (a recorded set skips it)
    demonstrate_jit = jax.jit(demonstrate)
    init_jit = jax.jit(init_placed, static_argnums=2)

    def init_state(keys, demos=None):
        if demos is None:
            return init_jit(keys, demonstrate_jit(keys), True)
        return init_jit(keys, demos, False)

    def collect_placed(agent, offline, carry, *args):
        (online, collector, epoch, key), records = collect(agent, offline, carry, *args)
        state = place(TrainState(agent, offline, online, collector, epoch, key), specs)
        return (state.online, state.collector, state.epoch, state.key), records

    def update_placed(state, n, mode):
        agent, info = update(state, n, mode)
        return place(state.replace(agent=agent), specs).agent, info

    def empty_online_placed(state):
        return place(state.replace(online=empty_online(state)), specs).online

    # the online buffer and the collector are donated: a collection epoch updates them in place
    # instead of holding two copies (the buffer can be tens of GB with pixels)
    collect_jit = jax.jit(collect_placed, static_argnums=3, donate_argnums=2)
    update_jit = jax.jit(
        update_placed, static_argnums=(1, 2), compiler_options=UPDATE_COMPILER_OPTIONS
    )

    def collect_state(state: TrainState, steps: int, share_on, active):
        carry = (state.online, state.collector, state.epoch, state.key)
        (online, collector, epoch, key), records = collect_jit(
            state.agent, state.offline, carry, steps, share_on, active
        )
        return state.replace(online=online, collector=collector, epoch=epoch, key=key), records

    def update_state(state: TrainState, n: int, mode: str):
        agent, info = update_jit(state, n, mode)
        return state.replace(agent=agent), info

    evaluate_jit = jax.jit(evaluate)
    jitted = _Jitted(demonstrate_jit, init_jit, collect_jit, update_jit, evaluate_jit)

    return Phases(
        protocol=p,
        num_seeds=num_seeds,
        init=init_state,
        collect=collect_state,
        update=update_state,
        evaluate=evaluate_jit,
        empty_online=jax.jit(empty_online_placed),
        lower=functools.partial(_lower, cfg, mesh, specs, jitted),
        mesh=mesh,
        state_specs=specs,
    )


def _layout(cfg: config_lib.Config, num_seeds: int) -> tuple[Any, Callable, Callable]:
    """(mesh or None, specs(state) -> its PartitionSpecs, place(tree, specs) -> the tree
    constrained to them inside a jitted function) for `cfg` and `num_seeds`: one seed splits
    its worlds (`phases.state_specs`), a sweep the leading seed axis of everything."""
    try:
        mesh = sharding.make_mesh(cfg.mesh)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from e
    if mesh is not None:  # mesh.devices=0 is resolved only now
        config_lib.check_mesh(cfg, mesh.size)
        if num_seeds > 1 and num_seeds % mesh.size:
            raise config_lib.ConfigError(
                f"--seeds: {num_seeds} seeds do not split over mesh.devices={mesh.size}"
            )
    if num_seeds > 1 and cfg.env.impl == "warp" and resolve_batch_mode(cfg.env.batch_mode) == "map":
        # one seed's worlds stepped one at a time hold a contact buffer each: no Warp batch to
        # fold the seeds' worlds into
        raise config_lib.ConfigError(
            "--seeds with env.impl='warp' folds the seeds' worlds into one Warp batch: set "
            "env.batch_mode=vmap (the default on a GPU)"
        )
    if num_seeds > 1:
        # Warp's shared buffers carry no seed axis (`SeedFoldedEnv`): they are copied
        specs = lambda state: jax.tree.map(
            lambda x, s: sharding.REPLICATED if s else sharding.split_unless_empty(x),
            state,
            shared_leaves(state),
        )
    else:
        specs = phases.state_specs

    def place(tree, spec_of):
        return sharding.constrain(mesh, tree, spec_of(tree))

    return mesh, specs, place


@dataclasses.dataclass(frozen=True)
class _Jitted:
    """The jitted programs of `compile_phases`, for `_lower`."""

    demonstrate: Any
    init: Any  # (keys, demos, whether the seeds' own, as `demonstrate` recorded them)
    collect: Any
    update: Any
    evaluate: Any


def _lower(
    cfg: config_lib.Config, mesh: Any, specs: Callable, jitted: _Jitted, keys: jax.Array,
    demos: Any = None, state: TrainState | None = None,
) -> Iterator[tuple[str, jax.stages.Lowered]]:  # fmt: skip
    """`Phases.lower`: the programs a run of `cfg` calls, lowered for its shapes (traced, not
    compiled) one at a time, as (name, program) pairs: Stage I's unless `state` (a resumed
    one) is given, then the epochs' and the evaluation's. The run's calls later find them
    compiled: jit's caches key on shapes, dtypes (weak types included) and static arguments,
    not values. The physics programs come first: they take longest to compile, so
    `precompile` starts them while the learner's are still being traced."""
    fresh = state is None
    if fresh:
        if demos is None:
            traced = jitted.demonstrate.trace(keys)
            yield "demos", traced.lower()
            traced = jitted.init.trace(keys, _abstract(traced.out_avals), True)
        else:
            traced = jitted.init.trace(keys, demos, False)
        yield "init", traced.lower()
        state = _abstract(traced.out_avals[0])
        if mesh is not None:  # where `place` left it, as the next call finds it
            state = jax.tree.map(
                lambda a, s: jax.ShapeDtypeStruct(
                    a.shape, a.dtype, weak_type=a.weak_type, sharding=s
                ),
                state,
                sharding.named(mesh, specs(state)),
            )
    warm, online = epochs_of(cfg)
    if warm + online:
        carry = (state.online, state.collector, state.epoch, state.key)
        flags = jax.ShapeDtypeStruct((), bool), jax.ShapeDtypeStruct((), jnp.int32)
        steps = cfg.train.steps_per_epoch
        yield "collect", jitted.collect.lower(state.agent, state.offline, carry, steps, *flags)
    yield "evaluate", jitted.evaluate.lower(state.agent, jax.eval_shape(jax.random.key, 0))
    n = cfg.train.updates_per_epoch
    if fresh and cfg.train.bc_steps:
        yield "update_bc", jitted.update.lower(state, cfg.train.bc_steps, "bc")
    if online:
        yield "update_online", jitted.update.lower(state, n, "online")
    if warm and cfg.train.warmup_updates == "critic":
        yield "update_critic", jitted.update.lower(state, n, "critic")


def _abstract(avals: Any) -> Any:
    """ShapeDtypeStructs of a traced program's outputs, weak types kept (an input's weak type
    is part of the key jit's cache looks up)."""
    return jax.tree.map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type), avals
    )


def compile_threads(workers: int) -> int:
    """Threads `precompile` compiles on: more than the cores would only share them."""
    return max(1, min(workers, os.cpu_count() or 1))


def precompile(
    lowered: Iterable[tuple[str, jax.stages.Lowered]],
    workers: int,
    kernels: Callable[[], None] | None = None,
) -> dict[str, float]:
    """Compiles the (name, program) pairs of `lowered` (`Phases.lower`) on up to `workers`
    threads at once, each as soon as it arrives, so the programs still to be traced (Python,
    on this thread) are traced while the first ones compile (XLA, one core each, the GIL
    released). Returns the seconds each program took to compile, ``"trace"``: the seconds
    spent drawing programs from `lowered`, and ``"wall"``: the whole. `kernels` (waiting
    for `envs.warp_kernels`' child process) runs first, on a thread of its own, as
    ``"warp_kernels"``."""
    threads = compile_threads(workers) + (kernels is not None)

    def timed(job):
        t0 = time.perf_counter()
        job()
        return time.perf_counter() - t0

    t0 = time.perf_counter()
    futures, trace = {}, 0.0
    # the pool starts a thread per job only up to `threads`: more than the programs cost none
    with ThreadPoolExecutor(max_workers=threads) as pool:
        if kernels is not None:
            futures["warp_kernels"] = pool.submit(timed, kernels)
        programs = iter(lowered)
        while True:
            t = time.perf_counter()
            item = next(programs, None)
            trace += time.perf_counter() - t
            if item is None:
                break
            name, low = item
            futures[name] = pool.submit(timed, low.compile)
        seconds = {name: f.result() for name, f in futures.items()}
    return {**seconds, "trace": trace, "wall": time.perf_counter() - t0}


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
    """Peak and current memory of this process's first accelerator (GiB); empty where the
    backend keeps no statistics (CPU)."""
    stats = jax.local_devices()[0].memory_stats() or {}
    gib = 1024.0**3
    out = {}
    if "peak_bytes_in_use" in stats:
        out["system/device_peak_gib"] = stats["peak_bytes_in_use"] / gib
    if "bytes_in_use" in stats:
        out["system/device_in_use_gib"] = stats["bytes_in_use"] / gib
    return out


def abstract_state(cfg: config_lib.Config, num_seeds: int = 1) -> TrainState:
    """Shapes and dtypes of the `TrainState` of `cfg` (``jax.eval_shape``: nothing runs)."""
    p = phases.protocol(cfg, split_worlds=num_seeds == 1, num_seeds=num_seeds)
    init = functools.partial(phases.init, p)
    if num_seeds > 1:
        init = jax.vmap(init, in_axes=(0, None))
    return jax.eval_shape(init, seed_keys(tuple(range(num_seeds))), recorded_demos(cfg))[0]


def check_pretrained_encoder(cfg: config_lib.Config) -> None:
    """A fresh run's ``encoder.init_from`` must be an encoder file that fits the agent's
    encoders: ``ConfigError`` naming the key otherwise, before anything compiles."""
    key, encoder = config_lib.encoder_of(cfg)
    if not encoder.init_from:
        return
    if not Path(encoder.init_from).is_file():
        raise config_lib.ConfigError(f"{key}.init_from: no file {encoder.init_from}")
    try:
        checkpoint.abstract_policy(cfg).with_pretrained_encoder()
    except ValueError as e:
        raise config_lib.ConfigError(f"{key}.{str(e).removeprefix('encoder.')}") from None


def recorded_demos(cfg: config_lib.Config) -> tuple[Any, dict] | None:
    """Stage I's recorded demonstrations (`phases.load_demonstrations`) when the config names a
    set (``train.demos_path``), else None (the demonstrator records them in the run)."""
    if not cfg.train.demos_path:
        return None
    return phases.load_demonstrations(phases.protocol(cfg, split_worlds=False))


# ---------------------------------------------------------------------------------- the loop
@dataclasses.dataclass
class _Session:
    """What one process of a run works with: the phases, the seeds, the logger (brax's
    ``progress_fn``: every row goes through it) and the checkpoint manager."""

    cfg: config_lib.Config
    ph: Phases
    seeds: tuple[int, ...]
    logger: RunLogger
    mngr: Any

    def per_seed(self, tree: Any) -> list[Any]:
        return [seed_slice(tree, i, len(self.seeds)) for i in range(len(self.seeds))]

    def steps_of(self, state: TrainState) -> list[int]:
        return [int(x) for x in self.per_seed(sharding.fetch(state.agent.step))]

    def evaluate(self, state: TrainState, env_steps: int, tag: str, rounds: int = 1) -> list[dict]:
        """Held-out evaluation of every seed, logged under `tag`; returns the rows. With `rounds`
        > 1 the evaluation runs again on fresh starts (`train.final_eval_rounds`), pooled."""
        t0 = time.perf_counter()
        key = jax.random.key(self.cfg.train.eval_seed)
        keys = [key, *(jax.random.fold_in(key, r) for r in range(1, rounds))]
        outs = [self.per_seed(sharding.fetch(self.ph.evaluate(state.agent, k))) for k in keys]
        rows = []
        for seed, parts in zip(self.seeds, zip(*outs, strict=True), strict=True):
            part = evaluator.pooled(parts)
            row = evaluator.eval_row(part, self.ph.protocol.full_depth, self.cfg.env.control_dt)
            row["time/eval_s"] = time.perf_counter() - t0
            self.logger.log(env_steps, row, stage=tag, seed=seed)
            rows.append(row)
        return rows

    def save(self, state: TrainState, epoch: int, env_steps: int) -> None:
        if not self.cfg.train.checkpoint_buffer:
            state = state.replace(online=None)
        meta = {
            "config": config_lib.to_dict(self.cfg),
            "seeds": list(self.seeds),
            "env_steps": env_steps,
            "logger": self.logger.state_dict(),
        }
        checkpoint.save(self.mngr, epoch, state, meta)

    def resume(self) -> tuple[TrainState, int, int]:
        """(state, epoch, env steps) of the run's last checkpoint."""
        abstract = abstract_state(self.cfg, len(self.seeds))
        if not self.cfg.train.checkpoint_buffer:
            abstract = abstract.replace(online=None)
        shardings = self.ph.state_shardings(abstract)
        state, meta = checkpoint.restore(self.logger.run_dir, abstract, shardings=shardings)
        if meta["seeds"] != list(self.seeds):
            raise checkpoint.CheckpointError(
                f"{self.logger.run_dir}: checkpoint holds seeds {meta['seeds']}, asked for "
                f"{list(self.seeds)}"
            )
        if state.online is None:  # saved without its online buffer: start a fresh one
            state = state.replace(online=self.ph.empty_online(state))
        self.logger.load_state_dict(meta["logger"])
        self.logger.console(
            f"resumed from checkpoint {meta['epoch']} ({meta['env_steps']:,d} env steps)"
        )
        return state, meta["epoch"], meta["env_steps"]

    def precompile(self, state: TrainState | None = None) -> None:
        """Traces and compiles the programs the run will call (Stage I's too, unless resuming
        from `state`), compiling each on one of `train.compile_workers` threads as soon as it
        is traced, before any is called; logged at stage "compile" (`time/lower_s`: the
        tracing, `time/trace_and_compile_s`: the whole, `time/compile_<program>_s`; under Warp
        also `time/compile_warp_kernels_s`)."""
        workers = compile_threads(self.cfg.train.compile_workers)
        env_cfg = self.ph.protocol.env.cfg

        def kernels() -> None:  # Warp's, in a process of their own (`envs.warp_kernels`)
            if failed := warp_kernels.build(env_cfg):
                self.logger.console(
                    f"warning: building Warp's kernels ahead failed ({failed}); each builds "
                    "at its first launch instead"
                )

        kernels = None if env_cfg.impl == "jax" else kernels
        self.logger.console(
            f"compiling the run's programs as they are traced, on {workers} threads"
            + ("" if kernels is None else ", and Warp's kernels in a process of their own")
        )
        lowered = self.ph.lower(seed_keys(self.seeds), recorded_demos(self.cfg), state)
        seconds = precompile(lowered, workers, kernels)
        row = {"time/lower_s": seconds.pop("trace")}
        row["time/trace_and_compile_s"] = seconds.pop("wall")
        row.update({f"time/compile_{name}_s": s for name, s in seconds.items()})
        for seed in self.seeds:
            self.logger.log(0, row, stage="compile", seed=seed)
        programs = [name for name in seconds if name != "warp_kernels"]
        self.logger.console(
            f"compiled {len(programs)} programs ({', '.join(programs)}) in "
            f"{row['time/trace_and_compile_s']:.1f} s, {row['time/lower_s']:.1f} s of it tracing"
        )

    def stage_one(self) -> TrainState:
        """Stage I: the demonstrations, then behaviour cloning; logged, evaluated, saved."""
        tc = self.cfg.train
        t0 = time.perf_counter()
        state, stats = self.ph.init(seed_keys(self.seeds), recorded_demos(self.cfg))
        # a pretrained encoder replaces the random one before anything learns (host side: its
        # weights are not baked into the init program)
        state = state.replace(agent=state.agent.with_pretrained_encoder())
        if source := config_lib.encoder_of(self.cfg)[1].init_from:
            self.logger.console(f"encoders start from {source}")
        for seed, row in zip(self.seeds, self.per_seed(sharding.fetch(stats)), strict=True):
            self.logger.log(0, {**row, "time/demos_s": time.perf_counter() - t0}, "demos", seed)
        if tc.bc_steps:
            t0 = time.perf_counter()
            state, info = self.ph.update(state, tc.bc_steps, "bc")
            info = self.per_seed(sharding.fetch(info))
            for seed, row, steps in zip(self.seeds, info, self.steps_of(state), strict=True):
                row = {**row, "time/bc_s": time.perf_counter() - t0}
                row["train/gradient_steps"] = steps
                self.logger.log(0, row, stage="bc", seed=seed)
        if sum(epochs_of(self.cfg)):
            self.evaluate(state, 0, "after_bc")
        self.save(state, 0, 0)
        return state

    def epoch(self, state: TrainState, epoch: int, env_steps: int) -> tuple[TrainState, int]:
        """Stage II/III epoch `epoch`: collection, then (Stage III, or a critic warm-up)
        updates; logged with the progress line. Returns the state and the env steps so far."""
        cfg, tc = self.cfg, self.cfg.train
        t0 = time.perf_counter()
        warm = epoch <= epochs_of(cfg)[0]
        share_on = jnp.asarray(cfg.method["interventions"] and not warm)
        active = epoch_control_steps(cfg, epoch)
        state, out = self.ph.collect(
            state, tc.steps_per_epoch, share_on, jnp.asarray(active, jnp.int32)
        )
        # a sync per epoch (one dispatch latency, against seconds of work) splits its time
        jax.block_until_ready(state.online)
        t_collect = time.perf_counter() - t0
        info = {}
        critic_warmup = warm and tc.warmup_updates == "critic"
        if not warm or critic_warmup:  # Stage II takes no gradient step, or critic steps only
            mode = "critic" if critic_warmup else "online"
            state, info = self.ph.update(state, tc.updates_per_epoch, mode)
        b = self.ph.protocol.num_envs
        env_steps += b * active
        out, info = sharding.fetch((out, info))
        # the steps this epoch took, cut per seed: a sweep's records lead with the seed axis
        out = [jax.tree.map(lambda x, n=active: x[:n], part) for part in self.per_seed(out)]
        rate = b * active / (time.perf_counter() - t0)
        t_update = time.perf_counter() - t0 - t_collect  # with the metrics' transfer
        memory = device_memory()
        stage = "warmup" if warm else "online"
        rows = []
        parts = (self.seeds, out, self.per_seed(info), self.steps_of(state))
        for seed, part, extra, steps in zip(*parts, strict=True):
            extra = dict(extra)
            extra["train/gradient_steps"] = steps
            extra["time/env_steps_per_s"] = rate
            extra["time/collect_s"] = t_collect  # compilation included on the first epochs
            extra["time/update_s"] = t_update
            extra.update(memory)
            row = self.logger.log_collect(
                env_steps, part, cfg.env.control_dt, stage=stage, extra=extra, seed=seed
            )
            rows.append(row)
        self.logger.progress(stage, epoch, sum(epochs_of(cfg)), env_steps, rows)
        return state, env_steps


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
    tc = cfg.train
    mngr = checkpoint.manager(Path(logger.run_dir) / checkpoint.CHECKPOINT_DIR)
    run = _Session(cfg, compile_phases(cfg, len(seeds)), seeds, logger, mngr)
    if resume:
        state, start, env_steps = run.resume()
        if tc.compile_workers:
            run.precompile(state)
    else:
        check_pretrained_encoder(cfg)
        if tc.compile_workers:
            run.precompile()
        state, start, env_steps = run.stage_one(), 0, 0
    warm_epochs, online_epochs = epochs_of(cfg)
    total = warm_epochs + online_epochs
    for epoch in range(start + 1, total + 1):
        state, env_steps = run.epoch(state, epoch, env_steps)
        online_epoch = epoch - warm_epochs
        due = online_epoch > 0 and bool(tc.eval_every) and online_epoch % tc.eval_every == 0
        if due and epoch < total:
            run.evaluate(state, env_steps, "online")
        # every process of a multi-host run stops after the same epoch: process 0's clock
        out_of_time = bool(tc.time_limit_min) and logger.elapsed_s > 60 * tc.time_limit_min
        out_of_walltime = bool(walltime_s) and time.perf_counter() - t_start > walltime_s
        if tc.time_limit_min or walltime_s:
            out_of_time, out_of_walltime = (bool(v) for v in sharding.agreed(
                np.array([out_of_time, out_of_walltime])))  # fmt: skip
        every = bool(tc.checkpoint_every) and epoch % tc.checkpoint_every == 0
        if epoch == total or out_of_time or out_of_walltime or every:
            run.save(state, epoch, env_steps)
        if out_of_walltime and not out_of_time and epoch < total:
            logger.console(
                f"walltime reached after epoch {epoch}: checkpointed; continue with "
                f"--resume {logger.run_dir}"
            )
            return None
        if out_of_time:
            logger.console(f"time limit of {tc.time_limit_min} min reached after epoch {epoch}")
            break
    return run.evaluate(state, env_steps, "final", tc.final_eval_rounds)
