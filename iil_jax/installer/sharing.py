"""Control sharing (paper Sec. 3.2.3): the agent drives; the scripted installer watches every world
and takes over when a predicate fires, for one recovery segment, then hands back.

    sharing = ControlSharing(installer, batch_env)
    ss = sharing.reset(key)
    loop:
        agent_action = policy(ss.env.obs)          # (B, 7); unused where ss.installer_drives
        ss, out = sharing.step(ss, agent_action)
        buffer <- out["transition"]                # executed action, intervened flag
        out["agent_must_replan"]                   # (B,) drop the chunk, plan afresh

Who drives a step is decided *before* it, from the observation the action is chosen on
(`ss.installer_drives`), so a chunked agent knows whether its next action will be used:

* a segment starts when any predicate fires on the current observation (the installer is put
  into a recovery: back out, pivot to a random side, wiggle, push on; or squaring up when the
  panel has not entered yet);
* it ends as soon as the cue has cleared and the corrective segment is over: no predicate fires,
  it lasted `min_takeover_steps`, and the installer is out of its recovery motions (inside the
  opening: pushing on again; before it: squared up by its aim, never pushing in). It does not
  carry an insertion to the seat: a hazard that persists keeps a predicate firing, and
  `max_takeover_steps` caps a segment in any case;
* the executed action is the installer's where it drives (`intervened=True`), the agent's
  elsewhere; `agent_must_replan` is set where the agent gets control back (or a world reset),
  so an interrupted chunk is dropped.

Metrics (all `installer/...`, per world (B,)): per step `intervened`, `takeover_start`,
`fired/<predicate>` (on the observation acted on), `trigger/<predicate>` (started this segment),
`hazard/<kind>` (of the step just taken: force or loaded tilt beyond the damage threshold, suction
lost); and where `done` (elsewhere the running counts of the episode so far), the finished
episode's `episode/steps`, `episode/intervention_rate`, `episode/takeover_s`,
`episode/takeovers`, `episode/hazards`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax.data import replay
from iil_jax.envs.window_insertion import State
from iil_jax.envs.wrappers import BatchEnv
from iil_jax.installer import expert as E
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.rollouts import split_keys
from iil_jax.pytree import where_worlds


@struct.dataclass
class SharingState:
    """Batched (B,) control-sharing state alongside the env state.

    env: the batch env state; watch: the predicates' history; expert: the installer's memory
    (advanced only while it drives); installer_drives (B,) bool: who drives the next step;
    segment_steps (B,) int32: steps into the current takeover; trigger (B,) int32: index into
    PREDICATES of the predicate that started it (-1: none); agent_must_replan (B,) bool: the agent
    must plan a fresh chunk before its next action; episode: per-episode accumulators; keys (B,);
    enabled (B,) bool: where the installer may take over (elsewhere it only watches: predicates
    and hazards are still logged, a no-sharing baseline inside the same program); inside_start (B,)
    bool: the current segment began with the panel inside the opening, so the installer recovers
    and pushes on (otherwise it squares the panel up before the opening, never pushing in).
    """

    env: State
    watch: P.WatchMemory
    expert: E.ExpertMemory
    installer_drives: jax.Array
    segment_steps: jax.Array
    trigger: jax.Array
    agent_must_replan: jax.Array
    episode: dict[str, jax.Array]
    keys: jax.Array
    enabled: jax.Array
    inside_start: jax.Array


def _zeros_episode(n: int) -> dict[str, jax.Array]:
    z = lambda dt: jnp.zeros((n,), dt)
    return {
        "steps": z(jnp.int32),
        "intervened": z(jnp.int32),
        "takeovers": z(jnp.int32),
        "hazards": z(jnp.int32),
    }


class ControlSharing:
    """The installer-in-the-loop wrapper around a `BatchEnv`. Pure, jittable methods."""

    def __init__(self, installer: E.Installer, batch_env: BatchEnv):
        self.installer = installer
        self.batch_env = batch_env
        self.cfg = installer.cfg
        self.geom = installer.geom
        self.num_envs = batch_env.num_envs

    # ------------------------------------------------------------------ helpers (batched)
    def _fired(self, cues: perception.Cues, watch: P.WatchMemory) -> dict[str, jax.Array]:
        return jax.vmap(lambda c, w: P.evaluate(self.cfg, self.geom, c, w))(cues, watch)

    def _decide(
        self,
        fired: dict[str, jax.Array],
        drives: jax.Array,
        segment_steps: jax.Array,
        trigger: jax.Array,
        expert_mem: E.ExpertMemory,
        cues: perception.Cues,
        keys: jax.Array,
        enabled: jax.Array,
        inside_start: jax.Array,
    ):
        """Who drives the next step. Returns (drives, segment_steps, trigger, expert memory,
        started, released, inside_start)."""
        cfg = self.cfg
        stack = jnp.stack([fired[name] for name in P.PREDICATES], axis=-1)  # (B, 5)
        any_fired = jnp.any(stack, axis=-1)
        # hand back once the cue has cleared and the correction is done: the installer is out
        # of its retract/pivot/wiggle motions and, for a panel still before the opening,
        # squared up (by its aim); a panel inside is handed back pushing on
        in_recovery = jnp.isin(expert_mem.phase, jnp.asarray(E.RECOVERY_PHASES))
        squared = jax.vmap(lambda c, m: E.aligned(cfg, c, m.aim_pos, m.aim_rot))(cues, expert_mem)
        corrected = ~in_recovery & (inside_start | squared)
        long_enough = segment_steps >= cfg.min_takeover_steps
        released = drives & (
            (corrected & long_enough & ~any_fired) | (segment_steps >= cfg.max_takeover_steps)
        )
        started = ~drives & any_fired & enabled
        inside_start = jnp.where(
            started, cues.depth(self.geom) > 0.0, inside_start & drives & ~released
        )
        forced = jax.vmap(lambda c, k, m: E.force_recovery(cfg, self.geom, c, k, m))(
            cues, keys, expert_mem
        )
        expert_mem = where_worlds(started, forced, expert_mem)
        # switching a world's sharing off ends its segment at once
        new_drives = ((drives & ~released) | started) & enabled
        first = jnp.argmax(stack, axis=-1).astype(jnp.int32)
        trigger = jnp.where(started, first, jnp.where(new_drives, trigger, -1))
        segment_steps = jnp.where(new_drives & ~started, segment_steps, 0).astype(jnp.int32)
        return new_drives, segment_steps, trigger, expert_mem, started, released, inside_start

    # ------------------------------------------------------------------ API
    def reset(self, key: jax.Array, enabled: jax.Array | None = None) -> SharingState:
        """Resets every world, the watcher and the installer; decides who drives the first step.
        enabled (B,) bool: where the installer may take over (default: everywhere)."""
        key_env, key_mem, key_decide, key_loop = jax.random.split(key, 4)
        n = self.num_envs
        enabled = jnp.ones((n,), bool) if enabled is None else jnp.asarray(enabled, bool)
        state = self.batch_env.reset(key_env)
        cues = perception.observe(state)
        watch = jax.vmap(lambda c: P.init_memory(self.cfg, self.geom, c))(cues)
        expert_mem = jax.vmap(lambda c, k: E.init_memory(self.cfg, self.geom, c, k))(
            cues, jax.random.split(key_mem, n)
        )
        drives, seg, trig, expert_mem, _, _, inside_start = self._decide(
            self._fired(cues, watch),
            jnp.zeros((n,), bool),
            jnp.zeros((n,), jnp.int32),
            -jnp.ones((n,), jnp.int32),
            expert_mem,
            cues,
            jax.random.split(key_decide, n),
            enabled,
            jnp.zeros((n,), bool),
        )
        return SharingState(
            env=state,
            watch=watch,
            expert=expert_mem,
            installer_drives=drives,
            segment_steps=seg,
            trigger=trig,
            agent_must_replan=jnp.ones((n,), bool),
            episode=_zeros_episode(n),
            keys=jax.random.split(key_loop, n),
            enabled=enabled,
            inside_start=inside_start,
        )

    def _episode(self, ep: dict, drives, started, hazard_count, ended) -> tuple[dict, dict]:
        """Episode accumulators advanced by this step, reset where the episode ended, and
        their `installer/episode/` metrics (meaningful where it ended). Leaves (B,)."""
        ep = {
            "steps": ep["steps"] + 1,
            "intervened": ep["intervened"] + drives.astype(jnp.int32),
            "takeovers": ep["takeovers"] + started.astype(jnp.int32),
            "hazards": ep["hazards"] + hazard_count,
        }
        metrics = {
            "installer/episode/steps": ep["steps"].astype(jnp.float32),
            "installer/episode/intervention_rate": ep["intervened"] / ep["steps"],
            "installer/episode/takeover_s": ep["intervened"] * self.geom.control_dt,
            "installer/episode/takeovers": ep["takeovers"].astype(jnp.float32),
            "installer/episode/hazards": ep["hazards"].astype(jnp.float32),
        }
        return jax.tree.map(lambda v: jnp.where(ended, 0, v), ep), metrics

    def step(self, ss: SharingState, agent_action: jax.Array) -> tuple[SharingState, dict]:
        """One lockstep step. agent_action (B, 7). Returns the next state and
        {"transition": `replay.transition` of the executed step, "agent_must_replan": (B,),
        "done": (B,), "metrics": {installer/...: (B,)}}."""
        cfg, geom = self.cfg, self.geom
        keys, key_act, key_init, key_decide = split_keys(ss.keys, 4)
        cues = perception.observe(ss.env)
        fired_now = self._fired(cues, ss.watch)

        # the installer acts on the same observation; its memory advances only while it drives
        inst_action, inst_mem = jax.vmap(
            lambda c, k, m, f: E.expert_policy(cfg, geom, c, k, m, allow_insert=f)
        )(cues, key_act, ss.expert, ss.inside_start)
        drives = ss.installer_drives
        expert_mem = where_worlds(drives, inst_mem, ss.expert)
        action = jnp.where(drives[:, None], inst_action, agent_action)

        nxt = self.batch_env.step(ss.env, action)
        ended = nxt.done > 0
        hazard = P.hazards(cfg, nxt.metrics, ss.watch.attached)
        hazard_count = sum(h.astype(jnp.int32) for h in hazard.values())

        # history: record the step's observation; restart it where the world was reset
        new_cues = perception.observe(nxt)
        upd = jax.vmap(lambda w, c: P.update_memory(cfg, geom, w, c))(ss.watch, new_cues)
        fresh = jax.vmap(lambda c: P.init_memory(cfg, geom, c))(new_cues)
        watch = where_worlds(ended, fresh, upd)
        fresh_expert = jax.vmap(lambda c, k: E.init_memory(cfg, geom, c, k))(new_cues, key_init)
        expert_mem = where_worlds(ended, fresh_expert, expert_mem)

        started_prev = drives & (ss.segment_steps == 0)
        ep, episode_metrics = self._episode(ss.episode, drives, started_prev, hazard_count, ended)

        # who drives the next step (decided on the new observation)
        seg = jnp.where(drives, ss.segment_steps + 1, 0)
        drives_reset = drives & ~ended
        seg = jnp.where(ended, 0, seg)
        trigger = jnp.where(ended, -1, ss.trigger)
        fired_next = self._fired(new_cues, watch)
        next_drives, seg, trigger, expert_mem, started, released, inside_start = self._decide(
            fired_next,
            drives_reset,
            seg,
            trigger,
            expert_mem,
            new_cues,
            key_decide,
            ss.enabled,
            ss.inside_start & ~ended,
        )
        # a finished segment starts the count of re-insertions afresh: the installer's attempt
        # was its own, not the agent's. The idle clock restarts when a segment starts (its cue
        # has been acted on: it clears, so the installer hands back once its correction is done
        # unless the stall persists for another idle window) and when it ends
        restart = started | released
        watch = watch.replace(
            entries=jnp.where(released, watch.entered.astype(jnp.int32), watch.entries),
            idle=jnp.where(restart, 0, watch.idle),
            best_depth=jnp.where(restart, new_cues.depth(geom), watch.best_depth),
        )
        must_replan = ~next_drives & (drives | ended)

        transition = replay.transition(
            observations=ss.env.obs,
            actions=action,
            rewards=nxt.reward,
            terminated=nxt.info["terminated"] > 0,
            truncated=nxt.info["truncated"] > 0,
            intervened=drives,
            next_observations=nxt.info["terminal_obs"],
        )
        metrics = {
            **_step_metrics(drives, started_prev, ss.trigger, fired_now, hazard),
            **episode_metrics,
        }
        new_ss = SharingState(
            env=nxt,
            watch=watch,
            expert=expert_mem,
            installer_drives=next_drives,
            segment_steps=seg,
            trigger=trigger,
            agent_must_replan=must_replan,
            episode=ep,
            keys=keys,
            enabled=ss.enabled,
            inside_start=inside_start,
        )
        return new_ss, {
            "transition": transition,
            "agent_must_replan": must_replan,
            "done": ended,
            "metrics": metrics,
        }


def _step_metrics(drives, started, trigger, fired: dict, hazard: dict) -> dict[str, jax.Array]:
    """{installer/...: (B,) float} of one step: who drove, where a takeover started and on which
    predicate (`trigger`, its index in PREDICATES), what fired, and which hazards occurred."""
    f32 = lambda b: b.astype(jnp.float32)
    return {
        "installer/intervened": f32(drives),
        "installer/takeover_start": f32(started),
        **{f"installer/fired/{k}": f32(v) for k, v in fired.items()},
        **{
            f"installer/trigger/{name}": f32(started & (trigger == i))
            for i, name in enumerate(P.PREDICATES)
        },
        **{f"installer/hazard/{k}": f32(v) for k, v in hazard.items()},
    }


# ----------------------------------------------------------------------------- action chunks


@struct.dataclass
class ChunkQueue:
    """Per-world open-loop action chunks: actions (B, h, 7) and the next index (B,) int32."""

    actions: jax.Array
    index: jax.Array

    @classmethod
    def empty(cls, num_envs: int, horizon: int, action_dim: int = 7) -> ChunkQueue:
        """A queue that asks for a plan at the first step."""
        return cls(
            actions=jnp.zeros((num_envs, horizon, action_dim), jnp.float32),
            index=jnp.full((num_envs,), horizon, jnp.int32),
        )

    def needs_plan(self, must_replan: jax.Array) -> jax.Array:
        """(B,) bool: the chunk is used up, or control just came back (it was interrupted)."""
        return must_replan | (self.index >= self.actions.shape[1])


def next_chunk_action(
    queue: ChunkQueue, fresh_chunk: jax.Array, must_replan: jax.Array
) -> tuple[jax.Array, ChunkQueue, jax.Array]:
    """Takes the next action of each world's chunk, replacing the chunk by `fresh_chunk`
    (B, h, 7), planned on the current observation, where a plan is needed.

    Returns (action (B, 7), the advanced queue, replanned (B,) bool). Under control sharing pass
    `ss.agent_must_replan`; while the installer drives the agent's action is discarded, and on
    hand-back `agent_must_replan` drops whatever was left of the interrupted chunk."""
    replan = queue.needs_plan(must_replan)
    actions = jnp.where(replan[:, None, None], fresh_chunk, queue.actions)
    index = jnp.where(replan, 0, queue.index)
    action = jnp.take_along_axis(actions, index[:, None, None], axis=1)[:, 0]
    return action, ChunkQueue(actions=actions, index=index + 1), replan
