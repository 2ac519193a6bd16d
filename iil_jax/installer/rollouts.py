"""Batched rollouts of the scripted expert over a `BatchEnv`: one jitted program each.

* `expert_rollout`: a `lax.scan` of T lockstep steps that records every transition (demos),
  or a loop that stops once each world has ended the episodes it is to give.
* `evaluate_expert`: a `lax.while_loop` that runs until every world has finished its first
  episode (or the horizon), accumulating per-episode statistics (success, time to seat, peak
  force, recoveries); nothing per-step is stored, so 1,000 worlds fit easily.

The expert's memory is re-initialised wherever the batch env auto-resets a world.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax.envs.window_insertion import State
from iil_jax.envs.wrappers import BatchEnv, resolve_batch_mode
from iil_jax.installer import perception
from iil_jax.installer.expert import (
    PHASES,
    PIVOT,
    RETRACT,
    ExpertMemory,
    Installer,
    expert_policy,
    init_memory,
)
from iil_jax.pytree import where_worlds


def batched(batch_mode: str, fn: Callable, *args):
    """Maps `fn` over the leading axis of `args`: vmap on accelerators, lax.map on CPU, as the
    batch env does (vmapped MJX functions are slow on XLA:CPU)."""
    if resolve_batch_mode(batch_mode) == "vmap":
        return jax.vmap(fn)(*args)
    return jax.lax.map(lambda a: fn(*a), args)


def split_keys(keys: jax.Array, n: int) -> tuple[jax.Array, ...]:
    """(B,) keys -> n arrays of (B,) keys."""
    parts = jax.vmap(lambda k: jax.random.split(k, n))(keys)
    return tuple(parts[:, i] for i in range(n))


@struct.dataclass
class ExpertCarry:
    """Batched loop state: env states, expert memories and per-world keys (B,)."""

    state: State
    memory: ExpertMemory
    keys: jax.Array


def _init_memories(installer: Installer, state: State, keys: jax.Array) -> ExpertMemory:
    cues = perception.observe(state)
    return jax.vmap(lambda c, k: init_memory(installer.cfg, installer.geom, c, k))(cues, keys)


def init_carry(installer: Installer, batch_env: BatchEnv, key: jax.Array) -> ExpertCarry:
    """Resets every world (random initial conditions) and the expert's memory."""
    key_env, key_mem, key_loop = jax.random.split(key, 3)
    state = batch_env.reset(key_env)
    mem_keys = jax.random.split(key_mem, batch_env.num_envs)
    memory = _init_memories(installer, state, mem_keys)
    return ExpertCarry(
        state=state, memory=memory, keys=jax.random.split(key_loop, batch_env.num_envs)
    )


def expert_step(
    installer: Installer, batch_env: BatchEnv, carry: ExpertCarry
) -> tuple[ExpertCarry, dict[str, Any]]:
    """One lockstep step of all worlds under the expert. Returns the next carry and the
    transition record: obs (the observation acted on), action (B, 7), reward, terminated,
    truncated, done, success, diverged (B,), next_obs (the step's last observation, before any
    reset), phase (B,) the expert phase that chose the action, recovery_start and pivot_start
    (B,) bool, pivot_dir (B,)."""
    cfg, geom = installer.cfg, installer.geom
    keys, key_act, key_init = split_keys(carry.keys, 3)
    cues = perception.observe(carry.state)
    act = lambda c, k, m: expert_policy(cfg, geom, c, k, m)
    action, memory = jax.vmap(act)(cues, key_act, carry.memory)
    nxt = batch_env.step(carry.state, action)
    fresh = _init_memories(installer, nxt, key_init)
    ended = nxt.done > 0
    record = {
        "observations": carry.state.obs,
        "actions": action,
        "rewards": nxt.reward,
        "terminated": nxt.info["terminated"] > 0,
        "truncated": nxt.info["truncated"] > 0,
        "done": ended,
        "success": nxt.info["success"] > 0,
        "diverged": nxt.info["diverged"] > 0,
        "next_observations": nxt.info["terminal_obs"],
        "phase": memory.phase,
        "recovery_start": (memory.phase == RETRACT) & (memory.phase_steps == 0),
        # a recovery whose retraction ends the expert's tries squares up instead of pivoting
        "pivot_start": (memory.phase == PIVOT) & (memory.phase_steps == 0),
        "pivot_dir": memory.pivot_dir,
        "max_contact_force": nxt.metrics["env/max_contact_force"],
    }
    memory = where_worlds(ended, fresh, memory)
    return ExpertCarry(state=nxt, memory=memory, keys=keys), record


def expert_rollout(
    installer: Installer,
    batch_env: BatchEnv,
    carry: ExpertCarry,
    num_steps: int,
    episodes: jax.Array | None = None,
) -> tuple[ExpertCarry, dict[str, Any]]:
    """`num_steps` lockstep steps in one scan; records stacked to (num_steps, B, ...).

    With `episodes` (``int[B]``) the loop stops once every world ``w`` has ended
    ``episodes[w]`` episodes (a demo set needs no step after that): the records of the steps
    not taken are zeros, and the carry is that of the last step taken."""

    def step(c):
        return expert_step(installer, batch_env, c)

    if episodes is None:
        return jax.lax.scan(lambda c, _: step(c), carry, None, length=num_steps)
    _, example = jax.eval_shape(step, carry)
    records = jax.tree.map(lambda s: jnp.zeros((num_steps, *s.shape), s.dtype), example)
    ended = jnp.zeros(batch_env.num_envs, jnp.int32)

    def more(loop):
        i, _, _, ended = loop
        return (i < num_steps) & jnp.any(ended < episodes)

    def body(loop):
        i, c, records, ended = loop
        c, rec = step(c)
        records = jax.tree.map(lambda r, x: r.at[i].set(x), records, rec)
        return i + 1, c, records, ended + (rec["terminated"] | rec["truncated"])

    _, carry, records, _ = jax.lax.while_loop(more, body, (0, carry, records, ended))
    return carry, records


def evaluate_expert(
    installer: Installer, batch_env: BatchEnv, key: jax.Array
) -> dict[str, jax.Array]:
    """Runs every world's first episode to its end (success, drop, divergence or the horizon)
    in one while loop. Returns per-world (B,) arrays: success, steps (episode length),
    terminated, truncated, diverged, recoveries, left/right pivots, peak contact force (N), and
    under impl=warp the steps whose solver stopped at its iteration limit."""
    horizon = installer.env.cfg.horizon
    n = batch_env.num_envs
    carry = init_carry(installer, batch_env, key)
    zeros_i = jnp.zeros((n,), jnp.int32)
    stats = {
        "finished": jnp.zeros((n,), bool),
        "success": jnp.zeros((n,), bool),
        "terminated": jnp.zeros((n,), bool),
        "truncated": jnp.zeros((n,), bool),
        "diverged": jnp.zeros((n,), bool),
        "steps": zeros_i,
        "recoveries": zeros_i,
        "pivots_left": zeros_i,
        "pivots_right": zeros_i,
        "peak_force": jnp.zeros((n,), jnp.float32),
    }
    at_limit = "env/solver_iteration_limit" in carry.state.metrics  # impl=warp only
    if at_limit:
        stats["solver_limit_steps"] = zeros_i

    def cond(loop):
        t, _, st = loop
        return (t < horizon) & ~jnp.all(st["finished"])

    def body(loop):
        t, c, st = loop
        c, rec = expert_step(installer, batch_env, c)
        live = ~st["finished"]
        i32 = lambda b: (b & live).astype(jnp.int32)
        start, pivot = rec["recovery_start"], rec["pivot_start"]
        limit_steps = st.get("solver_limit_steps")
        st = {
            "finished": st["finished"] | rec["done"],
            "success": st["success"] | (rec["success"] & live),
            "terminated": st["terminated"] | (rec["terminated"] & live),
            "truncated": st["truncated"] | (rec["truncated"] & live),
            "diverged": st["diverged"] | ((c.state.info["diverged"] > 0) & live),
            "steps": st["steps"] + live.astype(jnp.int32),
            "recoveries": st["recoveries"] + i32(start),
            "pivots_left": st["pivots_left"] + i32(pivot & (rec["pivot_dir"] > 0)),
            "pivots_right": st["pivots_right"] + i32(pivot & (rec["pivot_dir"] < 0)),
            "peak_force": jnp.where(
                live, jnp.maximum(st["peak_force"], rec["max_contact_force"]), st["peak_force"]
            ),
        }
        if at_limit:
            hit = c.state.metrics["env/solver_iteration_limit"] > 0
            st["solver_limit_steps"] = limit_steps + i32(hit)
        return t + 1, c, st

    _, _, stats = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry, stats))
    return stats


__all__ = [
    "PHASES",
    "ExpertCarry",
    "batched",
    "evaluate_expert",
    "expert_rollout",
    "expert_step",
    "init_carry",
    "split_keys",
]
