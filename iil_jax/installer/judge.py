"""Judging the installer's predicates by their consequences, which only a simulator can do.

A predicate fires on some observation. Was the takeover it asks for necessary? Fork the world
there and let the pilot (the human-aim demonstrator, or a trained agent) go on alone: the firing
was *necessary* if that unaided branch then meets a hazard or never seats (a jam, a stall, a
timeout or a drop), *unnecessary* if it seats cleanly.

A watch-only rollout of the pilot is exactly that fork, for every firing at once: with the
installer only watching, the pilot goes on unaided from every state where something fired, with
its own memory and random stream. So one rollout per pilot records

    cues (T, B, ...)   what the installer saw at each step (the observation acted on)
    hazard (T, B)      a damage event in the step taken from it (`predicates.hazards`)
    live (T, B)        the world's first episode had not ended before the step
    seated (B)         that episode ended at the seat

and the predicates of any `InstallerConfig` are replayed over the recorded cues
(`replay_predicates`, no physics), so thresholds can be swept from one rollout. `judge` labels
each firing (the onset of a predicate, not each step it stays on) and returns precision
(necessary / fired) and recall (of the failed episodes, the share in which the predicate fired
at or before the failure: the first hazard, or the end of an episode that did not seat).

Pilots are `(init, act)` pairs over a batch: `init(key, state) -> carry` and
`act(carry, state, key) -> (action (B, 7), carry)`; a pilot's carry is reset where a world
restarts (`restart`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax.envs.config import ACTION_DIM
from iil_jax.envs.window_insertion import State
from iil_jax.envs.wrappers import BatchEnv
from iil_jax.installer import expert as E
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.config import InstallerConfig
from iil_jax.installer.sharing import ChunkQueue, ControlSharing, next_chunk_action
from iil_jax.pytree import where_worlds


class Pilot(NamedTuple):
    """A batched policy with memory. restart(carry, state, where (B,), key) re-initialises the
    memory of the worlds in `where` (a reset, or control handed back by the installer)."""

    init: Callable[[jax.Array, State], Any]
    act: Callable[[Any, State, jax.Array], tuple[jax.Array, Any]]
    restart: Callable[[Any, State, jax.Array, jax.Array], Any]


def expert_pilot(installer: E.Installer, action_noise: float = 0.0) -> Pilot:
    """The scripted expert with `installer.cfg`'s aim (e.g. `HUMAN_AIM`: the demonstrator).

    action_noise > 0 adds N(0, action_noise^2) to the motion part of every action (a stand-in
    for an imperfect learned policy where no trained one is at hand)."""
    cfg, geom = installer.cfg, installer.geom

    def init(key, state):
        cues = perception.observe(state)
        keys = jax.random.split(key, cues.suction.shape[0])
        return jax.vmap(lambda c, k: E.init_memory(cfg, geom, c, k))(cues, keys)

    def act(mem, state, key):
        cues = perception.observe(state)
        key_act, key_noise = jax.random.split(key)
        keys = jax.random.split(key_act, cues.suction.shape[0])
        action, mem = jax.vmap(lambda c, k, m: E.expert_policy(cfg, geom, c, k, m))(cues, keys, mem)
        if action_noise:
            noise = action_noise * jax.random.normal(key_noise, action.shape)
            action = jnp.clip(action + noise.at[:, 6].set(0.0), -1.0, 1.0)
        return action, mem

    def restart(mem, state, where, key):
        return where_worlds(where, init(key, state), mem)

    return Pilot(init, act, restart)


def agent_pilot(agent: Any, horizon: int) -> Pilot:
    """A trained agent executing its chunks open loop (`horizon` steps each), as in training."""

    def init(key, state):
        n = jax.tree.leaves(state.obs)[0].shape[0]
        return ChunkQueue.empty(n, horizon, ACTION_DIM)

    def act(queue, state, key):
        fresh = agent.sample_actions(state.obs, key).reshape(-1, horizon, ACTION_DIM)
        no = jnp.zeros(queue.index.shape, bool)
        action, queue, _ = next_chunk_action(queue, fresh, no)
        return action, queue

    def restart(queue, state, where, key):
        return queue.replace(index=jnp.where(where, horizon, queue.index))

    return Pilot(init, act, restart)


def push_pilot(push: float = 0.4) -> Pilot:
    """A straight push along the insertion axis, suction held: what a naive policy does."""

    def act(carry, state, key):
        n = state.reward.shape[0]
        action = jnp.zeros((n, ACTION_DIM)).at[:, 0].set(push).at[:, 6].set(1.0)
        return action, carry

    return Pilot(lambda key, state: (), act, lambda carry, state, where, key: carry)


# ----------------------------------------------------------------------------- the unaided branch


def unaided_rollout(
    installer: E.Installer,
    batch_env: BatchEnv,
    pilot: Pilot,
    state: State,
    key: jax.Array,
    num_steps: int,
) -> dict[str, Any]:
    """Rolls `pilot` alone from `state` (B worlds) for `num_steps` steps, with the installer
    only watching. Returns the record described in the module docstring: cues (T, B, ...),
    hazard (T, B), live (T, B), seated (B), steps (B) of the first episode, and per step
    `hazard_kind` {name: (T, B)} and `max_contact_force` (T, B)."""
    cfg = installer.cfg
    key_pilot, key_loop = jax.random.split(key)
    carry = pilot.init(key_pilot, state)
    n = state.reward.shape[0]

    def body(loop, key):
        state, carry, live, seated = loop
        key_act, key_restart = jax.random.split(key)
        cues = perception.observe(state)
        action, carry = pilot.act(carry, state, key_act)
        nxt = batch_env.step(state, action)
        hazard = P.hazards(cfg, nxt.metrics, state.info["attached"])
        ended = nxt.done > 0
        carry = pilot.restart(carry, nxt, ended, key_restart)
        rec = {
            "cues": cues,
            "live": live,
            "hazard_kind": {k: v & live for k, v in hazard.items()},
            "max_contact_force": nxt.metrics["env/max_contact_force"],
        }
        seated = seated | (live & (nxt.info["success"] > 0))
        return (nxt, carry, live & ~ended, seated), rec

    init_loop = (state, carry, jnp.ones((n,), bool), jnp.zeros((n,), bool))
    (_, _, _, seated), rec = jax.lax.scan(body, init_loop, jax.random.split(key_loop, num_steps))
    rec["hazard"] = jnp.any(jnp.stack(list(rec["hazard_kind"].values())), axis=0)
    rec["seated"] = seated
    rec["steps"] = jnp.sum(rec["live"], axis=0)
    return rec


def replay_predicates(
    cfg: InstallerConfig, geom: perception.Geometry, cues: perception.Cues, live: jax.Array
) -> dict[str, jax.Array]:
    """Every predicate of `cfg` on recorded cues (leaves (T, B, ...)), as the watcher of
    `ControlSharing` would have evaluated them step by step: {name: (T, B) bool}, False where
    the episode had ended (`live` (T, B))."""
    cues = jax.tree.map(jnp.asarray, cues)
    first = jax.tree.map(lambda x: x[0], cues)
    mem0 = jax.vmap(lambda c: P.init_memory(cfg, geom, c))(first)

    def body(mem, xs):
        t, c = xs
        # the first observation is already in the initial memory; later ones are recorded
        mem = jax.lax.cond(
            t > 0,
            lambda m: jax.vmap(lambda w, ci: P.update_memory(cfg, geom, w, ci))(m, c),
            lambda m: m,
            mem,
        )
        fired = jax.vmap(lambda ci, w: P.evaluate(cfg, geom, ci, w))(c, mem)
        return mem, fired

    _, fired = jax.lax.scan(body, mem0, (jnp.arange(live.shape[0]), cues))
    return {k: v & live for k, v in fired.items()}


def shared_rollout(
    sharing: ControlSharing, pilot: Pilot, key: jax.Array, num_steps: int
) -> dict[str, jax.Array]:
    """The pilot as the policy under control sharing (the installer may take over) for
    `num_steps` lockstep steps, episodes auto-resetting. Returns per-step (T, B) records:
    intervened, takeover_start, done, success, hazard, and trigger/<predicate>."""
    key_reset, key_pilot, key_loop = jax.random.split(key, 3)
    ss = sharing.reset(key_reset)
    carry = pilot.init(key_pilot, ss.env)

    def body(loop, key):
        ss, carry = loop
        key_act, key_restart = jax.random.split(key)
        action, carry = pilot.act(carry, ss.env, key_act)
        ss, out = sharing.step(ss, action)
        # the pilot re-plans where control came back or the world restarted
        carry = pilot.restart(carry, ss.env, out["agent_must_replan"], key_restart)
        m = out["metrics"]
        rec = {
            "intervened": out["transition"]["intervened"],
            "takeover_start": m["installer/takeover_start"] > 0,
            "done": out["done"],
            "success": out["transition"]["terminated"] & (out["transition"]["rewards"] > 0),
            "episode_takeovers": m["installer/episode/takeovers"],
            "hazard": sum(m[f"installer/hazard/{k}"] for k in P.HAZARDS) > 0,
            **{f"trigger/{k}": m[f"installer/trigger/{k}"] > 0 for k in P.PREDICATES},
        }
        return (ss, carry), rec

    _, rec = jax.lax.scan(body, (ss, carry), jax.random.split(key_loop, num_steps))
    return rec


# ----------------------------------------------------------------------------- labels


def judge(
    fired: dict[str, np.ndarray], hazard: np.ndarray, live: np.ndarray, seated: np.ndarray
) -> dict[str, dict[str, float]]:
    """Precision and recall of each predicate (and of `any`), host side.

    fired {name: (T, B) bool}; hazard, live (T, B); seated (B,). A firing is the onset of a
    predicate (on now, off at the step before). It is necessary when the unaided branch from
    there meets a hazard (at that step or later) or the episode does not seat. An episode failed
    when it met a hazard or did not seat; its failure step is its first hazard, else its end.
    Returns {name: {fired, necessary, precision, recall, failed_episodes, episodes_fired}}
    (precision NaN where nothing fired; recall NaN where nothing failed)."""
    hazard = np.asarray(hazard, bool) & np.asarray(live, bool)
    live = np.asarray(live, bool)
    seated = np.asarray(seated, bool)
    steps = live.shape[0]
    # hazard at step t or later, per world
    hazard_after = np.flip(np.logical_or.accumulate(np.flip(hazard, 0), axis=0), 0)
    failed = ~seated | hazard.any(axis=0)
    first_hazard = np.where(hazard.any(axis=0), hazard.argmax(axis=0), steps)
    fail_step = np.where(hazard.any(axis=0), first_hazard, live.sum(axis=0))
    fired = {**fired, "any": np.any(np.stack([np.asarray(v) for v in fired.values()]), axis=0)}
    out = {}
    for name, f in fired.items():
        f = np.asarray(f, bool) & live
        onset = f & ~np.concatenate([np.zeros_like(f[:1]), f[:-1]], axis=0)
        necessary = onset & (hazard_after | ~seated[None])
        before = onset & (np.arange(steps)[:, None] <= fail_step[None])
        caught = before.any(axis=0) & failed
        n_fired, n_failed = int(onset.sum()), int(failed.sum())
        out[name] = {
            "fired": n_fired,
            "necessary": int(necessary.sum()),
            "precision": float(necessary.sum() / n_fired) if n_fired else float("nan"),
            "recall": float(caught.sum() / n_failed) if n_failed else float("nan"),
            "failed_episodes": n_failed,
            "episodes_fired": int(onset.any(axis=0).sum()),
        }
    return out


def outcome_counts(rec: dict[str, Any]) -> dict[str, int]:
    """Episode outcomes of an unaided rollout (host arrays)."""
    hazard = np.asarray(rec["hazard"]) & np.asarray(rec["live"])
    seated = np.asarray(rec["seated"])
    return {
        "episodes": int(seated.shape[0]),
        "seated": int(seated.sum()),
        "seated_clean": int((seated & ~hazard.any(axis=0)).sum()),
        "with_hazard": int(hazard.any(axis=0).sum()),
        **{
            f"with_{k}": int((np.asarray(v) & np.asarray(rec["live"])).any(axis=0).sum())
            for k, v in rec["hazard_kind"].items()
        },
    }


def with_overrides(cfg: InstallerConfig, overrides: dict[str, Any]) -> InstallerConfig:
    """`cfg` with some fields replaced, validated (for threshold sweeps)."""
    new = dataclasses.replace(cfg, **overrides)
    new.validate()
    return new


__all__ = [
    "Pilot",
    "agent_pilot",
    "expert_pilot",
    "judge",
    "outcome_counts",
    "push_pilot",
    "replay_predicates",
    "shared_rollout",
    "unaided_rollout",
    "with_overrides",
]
