"""The protocol's phases as pure functions of one `TrainState` (paper Sec. 3.2).

    init           agent, buffers, collector; Stage I's demonstrations into the offline buffer
    update_block   n gradient steps: behaviour cloning (Stage I), critic warm-up (Stage II) or
                   50/50 offline/online learning (Stage III)
    collect_epoch  a scanned epoch of batched envs, the agent's chunks and the installer's
                   takeovers, inserted into the online buffer (Stages II and III)

Each takes the static `Protocol` (what a config builds: the env, the installer, shapes) and the
state, and returns the new state with its metrics; `jit` wraps them in `loop.compile_phases`,
vmapped over a leading seed axis for sweeps. Keys are derived from the state's own key and its
epoch counter, so a resumed run draws exactly the keys the uninterrupted one would have.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax import config as config_lib
from iil_jax import sharding
from iil_jax.agents import AGENTS
from iil_jax.data import demo_format, replay
from iil_jax.envs import ACTION_DIM, BatchEnv, WindowInsertionEnv
from iil_jax.envs.wrappers import SeedFoldedEnv, ShardedBatchEnv
from iil_jax.installer import sharing
from iil_jax.installer.config import HUMAN_AIM
from iil_jax.installer.expert import Installer
from iil_jax.installer.rollouts import expert_rollout, init_carry


@struct.dataclass
class Collector:
    """What collection epochs carry: the control-sharing state (which holds the batched env
    state) and each world's queue of open-loop action chunks."""

    share: sharing.SharingState
    queue: sharing.ChunkQueue


@struct.dataclass
class TrainState:
    """Everything one seed's run is: what is jitted, vmapped over seeds and checkpointed.

    `online` is None in a checkpoint saved without its buffer (``train.checkpoint_buffer``)."""

    agent: Any
    offline: replay.ReplayBuffer  # Stage I's demonstrations, fixed after init
    online: replay.ReplayBuffer | None
    collector: Collector
    epoch: jax.Array  # int32: Stages II/III epochs collected so far (0 after Stage I)
    key: jax.Array  # the seed's training key; each epoch's keys are folded from it


@dataclasses.dataclass(frozen=True, eq=False)
class Protocol:
    """The static parts of a run, built once per config by `protocol`: the envs, the installer
    that takes over, the Stage I demonstrator, and the shapes the phases need."""

    cfg: config_lib.Config
    env: WindowInsertionEnv
    batch_env: BatchEnv | ShardedBatchEnv | SeedFoldedEnv  # the training worlds, cfg.env.num_envs
    demo_env: BatchEnv | SeedFoldedEnv  # Stage I's demo worlds (at most num_demos)
    eval_env: BatchEnv | ShardedBatchEnv | SeedFoldedEnv  # held-out episodes, one per world
    installer: Installer
    demonstrator: Installer
    control: sharing.ControlSharing
    agent_cls: type
    horizon: int  # steps per action chunk (1 for SAC)
    discount: float
    batch_size: int
    demo_steps: int  # Stage I lockstep steps
    mesh: Any = None  # the devices the worlds are split over (`iil_jax.sharding`), or None

    @property
    def num_envs(self) -> int:
        return self.batch_env.num_envs

    def split_batch(self, batch: Any) -> Any:
        """A learner batch split over the mesh along its rows: data-parallel updates."""
        return sharding.constrain(self.mesh, batch, sharding.split(0))

    @property
    def full_depth(self) -> float:
        """Insertion depth of the seat (m)."""
        return float(self.installer.geom.full_depth)


@functools.lru_cache(maxsize=8)
def protocol(cfg: config_lib.Config, split_worlds: bool = True, num_seeds: int = 1) -> Protocol:
    """The `Protocol` of `cfg` (cached: the same config builds its model and envs once). With
    `split_worlds` and a mesh of several devices (``mesh.devices``), the training worlds and the
    held-out episodes are split over it (`sharding`). For a sweep of `num_seeds` seeds the envs
    fold the seeds' worlds into one batch (`SeedFoldedEnv`), split over the mesh, if any, as the
    seeds are."""
    env = WindowInsertionEnv(cfg.env)
    mesh = sharding.make_mesh(cfg.mesh) if split_worlds or num_seeds > 1 else None
    fold = lambda n: _folded_envs(env, n, num_seeds, mesh)
    if num_seeds > 1:
        benv, eval_env = fold(cfg.env.num_envs), fold(cfg.train.eval_episodes)
    else:
        benv = BatchEnv(env) if mesh is None else _split_envs(env, cfg.env.num_envs, mesh)
        eval_env = BatchEnv.sized(env, cfg.train.eval_episodes)
        if mesh is not None and cfg.train.eval_episodes % mesh.size == 0:
            eval_env = _split_envs(env, cfg.train.eval_episodes, mesh)
    installer = Installer.make(env, cfg.installer)
    # Stage I's expert aims like a person unless told otherwise; takeovers use cfg.installer
    demo_cfg = cfg.installer
    if cfg.train.demo_aim == "human":
        demo_cfg = dataclasses.replace(demo_cfg, **HUMAN_AIM)
    # Stage I keeps num_demos episodes, as the paper's installer gives: a few demo worlds run
    # long enough for each to finish its share (an episode lasts at most a horizon), and
    # replay.from_episodes keeps their first episodes, not every restart after a seat
    demo_worlds = min(benv.num_envs, cfg.train.num_demos)
    demo_env = BatchEnv(env, demo_worlds) if num_seeds == 1 else fold(demo_worlds)
    agent_cfg = cfg.agent
    return Protocol(
        cfg=cfg,
        env=env,
        batch_env=benv,
        demo_env=demo_env,
        eval_env=eval_env,
        installer=installer,
        demonstrator=Installer.make(env, demo_cfg),
        control=sharing.ControlSharing(installer, benv),
        agent_cls=AGENTS[cfg.method["agent"]],
        horizon=agent_cfg.horizon,
        discount=agent_cfg.discount,
        batch_size=agent_cfg.batch_size,
        demo_steps=math.ceil(cfg.train.num_demos / demo_env.num_envs) * cfg.env.horizon,
        mesh=mesh if num_seeds == 1 else None,  # a sweep splits its seeds, not its worlds
    )


def _folded_envs(
    env: WindowInsertionEnv, num_envs: int, num_seeds: int, mesh: Any
) -> SeedFoldedEnv:
    """`num_envs` worlds per seed, the seeds' worlds stepped as one batch; on a mesh (whose size
    divides the seeds) each device steps the worlds of its seeds."""
    total = num_envs * num_seeds
    # under Warp each seed's contact buffer and the folded batch's hold exactly their worlds
    exact = functools.partial(BatchEnv.sized, env, exact=True)
    folded = exact(total) if mesh is None else _split_envs(env, total, mesh)
    return SeedFoldedEnv(exact(num_envs), folded, num_seeds)


def _split_envs(env: WindowInsertionEnv, num_envs: int, mesh: Any) -> ShardedBatchEnv:
    """`num_envs` worlds split over `mesh`: a `BatchEnv` of its share per device (under Warp,
    of an env whose contact buffer is sized for that share)."""
    return ShardedBatchEnv(BatchEnv.sized(env, num_envs // mesh.size, exact=True), mesh)


def init(
    p: Protocol, key: jax.Array, demos: tuple[replay.ReplayBuffer, dict] | None = None
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One seed's state after Stage I's data: the agent as created, the demonstrations in the
    offline buffer, an empty online buffer, the collector reset. Returns it with the demos'
    statistics (`train/demo_*`). `demos` (`load_demonstrations`) is a recorded set to use
    instead of recording the demonstrator's."""
    key_init, key_demo, key_train = jax.random.split(key, 3)  # key_demo: as `demonstrations`
    key_share, key_agent = jax.random.split(key_init)
    b = p.num_envs
    # the installer watches from the start; it may take over only in Stage III epochs of
    # methods with interventions (`collect_epoch`'s `share_on`)
    share = p.control.reset(key_share, enabled=jnp.zeros((b,), bool))
    agent = p.agent_cls.create(key_agent, share.env.obs, ACTION_DIM, p.cfg.agent)
    offline, stats = _demonstrations(p, key_demo) if demos is None else demos
    state = TrainState(
        agent=agent,
        offline=offline,
        online=empty_online(p, share.env.obs),
        collector=Collector(share=share, queue=sharing.ChunkQueue.empty(b, p.horizon)),
        epoch=jnp.zeros((), jnp.int32),
        key=key_train,
    )
    return state, stats


def empty_online(p: Protocol, obs: Any) -> replay.ReplayBuffer:
    """An empty online buffer for the training worlds' observations `obs` (leaves ``[B, ...]``)."""
    b = p.num_envs
    no = jnp.zeros(b, bool)
    example = replay.transition(obs, jnp.zeros((b, ACTION_DIM)), jnp.zeros(b), no, no, no, obs)
    return replay.init(example, p.cfg.train.buffer_capacity)


def demonstrations(p: Protocol, key: jax.Array) -> tuple[replay.ReplayBuffer, dict]:
    """The offline buffer and statistics `init` records for the seed of root `key` when given
    no set: the same draws, for a program of their own."""
    return _demonstrations(p, jax.random.split(key, 3)[1])


def _demonstrations(p: Protocol, key: jax.Array) -> tuple[replay.ReplayBuffer, dict]:
    """Stage I data: the demonstrator alone in lockstep -> offline buffer. The demo worlds run
    until each has ended the episodes it gives (`replay.from_episodes` deals them round-robin),
    at most `demo_steps` steps."""
    carry = init_carry(p.demonstrator, p.demo_env, key)
    b, n = p.demo_env.num_envs, p.cfg.train.num_demos
    episodes = -(-(n - jnp.arange(b)) // b)  # world w gives episodes w, w + b, ... < n
    _, rec = expert_rollout(p.demonstrator, p.demo_env, carry, p.demo_steps, episodes)
    keys = ("observations", "actions", "rewards", "terminated", "truncated", "next_observations")
    trans = replay.transition(
        **{k: rec[k] for k in keys},
        intervened=jnp.zeros_like(rec["terminated"]),  # demos are not takeovers
    )
    # a diverged demo world's last step is never bootstrapped from, as online
    offline, keep = replay.from_episodes(trans, p.cfg.train.num_demos, ~rec["diverged"])
    ended = keep & ((rec["terminated"] > 0) | (rec["truncated"] > 0))
    stats = {
        "train/demo_episodes_seated": jnp.sum(keep & (rec["success"] > 0)),
        "train/demo_episodes": jnp.sum(ended),
        "train/demo_transitions": offline.size,
        # the lockstep steps the demo worlds ran: the last one ends the last episode kept
        "train/demo_steps": jnp.max(jnp.where(keep.any(axis=1), jnp.arange(keep.shape[0]) + 1, 0)),
    }
    return offline, stats


@functools.lru_cache(maxsize=4)
def load_demonstrations(p: Protocol) -> tuple[replay.ReplayBuffer, dict[str, jax.Array]]:
    """Stage I data from the recorded set at ``train.demos_path``: its first ``num_demos``
    episodes as the offline buffer, with the statistics `init` logs. Raises ConfigError naming
    the key when the set is missing, malformed, too small or of another observation mode."""
    tc = p.cfg.train
    spec = p.env.observation_spec()
    try:
        demos = demo_format.load(tc.demos_path, spec)
    except demo_format.DemoFormatError as e:
        raise config_lib.ConfigError(f"train.demos_path: {e}") from e
    if demos.num_episodes < tc.num_demos:
        raise config_lib.ConfigError(
            f"train.demos_path: {tc.demos_path} holds {demos.num_episodes} episodes, "
            f"train.num_demos asks for {tc.num_demos}"
        )
    steps = int(demos.episode_start[tc.num_demos - 1] + demos.episode_length[tc.num_demos - 1])
    trans = demos.to_transitions()
    # the env's observation keys only: the offline and online halves of a batch must agree
    for name in ("observations", "next_observations"):
        trans[name] = {k: v for k, v in trans[name].items() if k in spec}
    trans = jax.tree.map(lambda x: jnp.asarray(x[:steps]), trans)
    offline, keep = replay.from_episodes(trans, tc.num_demos)
    stats = {
        "train/demo_episodes_seated": jnp.sum(keep & trans["terminated"] & (trans["rewards"] > 0)),
        "train/demo_episodes": jnp.sum(keep & (trans["terminated"] | trans["truncated"])),
        "train/demo_transitions": offline.size,
    }
    return offline, stats


def state_specs(state: TrainState) -> TrainState:
    """Where each part of a single-seed state lives on a mesh, as `PartitionSpec`s: the
    collector and the online buffer split along their world axes, the rest copied."""
    copied = lambda tree: jax.tree.map(lambda _: sharding.REPLICATED, tree)
    return TrainState(
        agent=copied(state.agent),
        offline=copied(state.offline),
        online=None if state.online is None else replay.buffer_specs(state.online),
        collector=jax.tree.map(sharding.split_unless_empty, state.collector),
        epoch=sharding.REPLICATED,
        key=sharding.REPLICATED,
    )


def epoch_keys(state: TrainState) -> tuple[jax.Array, jax.Array]:
    """(collection key, update key) of the state's current epoch."""
    key_collect, key_update = jax.random.split(jax.random.fold_in(state.key, state.epoch))
    return key_collect, key_update


def collect_epoch(
    p: Protocol, state: TrainState, steps: int, share_on: jax.Array, active: jax.Array
) -> tuple[TrainState, dict[str, jax.Array]]:
    """The next epoch's collection: `active` (<= `steps`) lockstep control steps of the agent's
    chunks and the installer's takeovers, inserted into the online buffer. Records are
    ``[steps, B]``; those past `active` are zeros.

    `share_on` and `active` are traced (not static), so warm-up epochs (the last one cut short)
    and online epochs share one program."""
    state = state.replace(epoch=state.epoch + 1)
    key, _ = epoch_keys(state)
    agent, h = state.agent, p.horizon
    share = state.collector.share
    share = share.replace(enabled=jnp.broadcast_to(share_on, share.enabled.shape))

    def body(carry, key):
        buf, ss, queue = carry
        fresh = agent.sample_actions(ss.env.obs, key).reshape(-1, h, ACTION_DIM)
        # an interrupted chunk is dropped: the agent re-plans when control comes back
        action, queue, _ = sharing.next_chunk_action(queue, fresh, ss.agent_must_replan)
        ss, out = p.control.step(ss, action)
        trans = out["transition"]
        # the executed (installer's, where it drove) action is what is stored; a diverged step
        # keeps its row but never serves as a TD target (its successor is invalid)
        buf = replay.insert(buf, trans, next_valid=ss.env.info["diverged"] == 0)
        rec = {
            "done": out["done"],
            "success": trans["terminated"] & (trans["rewards"] > 0),
            "reward": trans["rewards"],
            "intervened": trans["intervened"],
            "diverged": ss.env.info["diverged"],
            **out["metrics"],
        }
        # per-step rates some worlds report: pixels' 1 where culling could not apply, Warp's
        # 1 where Newton stopped at its iteration limit; each logged as its epoch mean
        for k in ("env/render_full", "env/solver_iteration_limit"):
            if k in ss.env.metrics:
                rec[k] = ss.env.metrics[k]
        return (buf, ss, queue), rec

    def maybe(carry, x):
        i, key = x
        # a real branch (skipped work) for one seed; a select under the seed vmap
        skip = lambda c, k: (c, jax.tree.map(jnp.zeros_like, jax.eval_shape(body, c, k)[1]))
        return jax.lax.cond(i < active, body, skip, carry, key)

    xs = (jnp.arange(steps), jax.random.split(key, steps))
    carry = (state.online, share, state.collector.queue)
    (online, share, queue), records = jax.lax.scan(maybe, carry, xs)
    return state.replace(online=online, collector=Collector(share=share, queue=queue)), records


UPDATE_MODES = ("bc", "critic", "online")


def update_block(
    p: Protocol, state: TrainState, n: int, mode: str
) -> tuple[TrainState, dict[str, jax.Array]]:
    """`n` gradient steps; returns the mean of their metrics.

    mode: "bc" (Stage I: behaviour cloning on the demonstrations), "critic" (Stage II's critic
    warm-up, 50/50 batches, the policy frozen) or "online" (Stage III, 50/50 batches)."""
    if mode not in UPDATE_MODES:
        raise ValueError(f"mode={mode!r}; allowed: {', '.join(UPDATE_MODES)}")
    h, gamma, batch_size = p.horizon, p.discount, p.batch_size
    if mode == "bc":  # before any epoch: the training key's own second half
        key = jax.random.split(state.key)[1]
    else:
        _, key = epoch_keys(state)

    def body(agent, key):
        if mode == "bc":
            batch = replay.sample_chunks(state.offline, key, batch_size, h, gamma)
            return agent.pretrain(p.split_batch(batch))
        batch = replay.sample_mixed(
            state.offline, state.online, key, batch_size, h, gamma,
            p.cfg.train.interventions_offline,
        )  # fmt: skip
        return agent.update(p.split_batch(batch), critic_only=mode == "critic")

    agent, infos = jax.lax.scan(body, state.agent, jax.random.split(key, n))
    return state.replace(agent=agent), jax.tree.map(jnp.mean, infos)
