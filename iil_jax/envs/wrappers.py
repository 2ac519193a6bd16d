"""Batching and auto-reset over `WindowInsertionEnv` worlds.

`BatchEnv.step` steps every world, then replaces each finished world (success, drop, timeout or
divergence) by a freshly randomised one, drawn from the world's own key. The transition's
`reward`, `done` and the info flags `terminated`, `truncated`, `diverged`, `success` still describe
the step that just ended, and `info["terminal_obs"]` holds its last observation, so a replay
buffer sees correct (s, a, r, s') even across resets.

Worlds are batched with `jax.vmap` on accelerators and with `jax.lax.map` on CPU, where vmapped
MJX stepping is pathologically slow (one world at a time, each scanning its own substeps, was
~80x faster on XLA:CPU). `lax.map` also turns the reset `cond` into a real branch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from iil_jax.envs.window_insertion import InitialCondition, State, WindowInsertionEnv


def resolve_batch_mode(batch_mode: str) -> str:
    """'auto' -> 'map' on CPU, 'vmap' on GPU/TPU."""
    if batch_mode != "auto":
        return batch_mode
    return "map" if jax.default_backend() == "cpu" else "vmap"


class BatchEnv:
    """`num_envs` worlds in lockstep with auto-reset. All methods are pure and jittable."""

    def __init__(self, env: WindowInsertionEnv, num_envs: int | None = None):
        self.env = env
        self.num_envs = num_envs or env.cfg.num_envs
        if env.cfg.impl == "warp" and self.num_envs > env.cfg.num_envs:
            # Warp preallocates contacts for env.cfg.num_envs worlds; more would drop contacts
            raise ValueError(
                f"BatchEnv of {self.num_envs} worlds on an impl='warp' env built for "
                f"num_envs={env.cfg.num_envs}: build the env with num_envs >= {self.num_envs}"
            )
        self.batch_mode = resolve_batch_mode(env.cfg.batch_mode)

    @classmethod
    def sized(cls, env: WindowInsertionEnv, num_envs: int) -> BatchEnv:
        """`num_envs` worlds of `env`; under Warp over a copy of `env` whose contact buffer
        holds them all (use `.env` of the result to step it)."""
        if env.cfg.impl == "warp" and num_envs > env.cfg.num_envs:
            env = WindowInsertionEnv(dataclasses.replace(env.cfg, num_envs=num_envs))
        return cls(env, num_envs)

    def _batched(self, fn: Callable, *args):
        if self.batch_mode == "vmap":
            return jax.vmap(fn)(*args)
        return jax.lax.map(lambda a: fn(*a), args)

    def reset(self, key: jax.Array, init: InitialCondition | None = None) -> State:
        """Batched reset: one key per world; `init` (batched, leading dim num_envs) pins starts."""
        keys = jax.random.split(key, self.num_envs)
        if init is None:
            state = self._batched(lambda k: self.env.reset(k), keys)
        else:
            state = self._batched(self.env.reset, keys, init)
        return _with_terminal_obs(state)

    def step(self, state: State, action: jax.Array) -> State:
        """Steps (num_envs,) worlds with actions (num_envs, 7), resetting finished ones."""
        if self.batch_mode == "map":
            # one world at a time: the reset is a real branch, taken only by finished worlds
            def one(s, a):
                nxt = self._step_world(s, a)
                return jax.lax.cond(nxt.done > 0, self._fresh, lambda x: x, nxt)

            return self._batched(one, state, action)
        # vmapped: every world computes a fresh start, finished ones take it. The select runs
        # outside vmap because Warp keeps its contact arrays shared by all worlds (not per world).
        nxt = jax.vmap(self._step_world)(state, action)
        fresh = jax.vmap(self._fresh)(nxt)
        done = nxt.done > 0

        def select(a, b):
            if a.ndim == 0 or a.shape[0] != self.num_envs:  # Warp's shared buffers: scratch
                return b
            return jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

        return jax.tree.map(select, fresh, nxt)

    def _step_world(self, state: State, action: jax.Array) -> State:
        nxt = self.env.step(state, action)
        return nxt.replace(info={**nxt.info, "terminal_obs": nxt.obs})

    def _fresh(self, s: State) -> State:
        """A new episode from the world's own key; reward, done, metrics and end flags stay those
        of the step that just ended."""
        key_reset, _ = jax.random.split(s.info["rng"])
        new = _with_terminal_obs(self.env.reset(key_reset))
        keep = ("terminated", "truncated", "diverged", "success", "terminal_obs")
        info = {**new.info, **{k: s.info[k] for k in keep}}
        return new.replace(reward=s.reward, done=s.done, metrics=s.metrics, info=info)


def _with_terminal_obs(state: State) -> State:
    return state.replace(info={**state.info, "terminal_obs": state.obs})
