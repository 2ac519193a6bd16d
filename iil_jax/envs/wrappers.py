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

from collections.abc import Callable

import jax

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
        self.batch_mode = resolve_batch_mode(env.cfg.batch_mode)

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
        return self._batched(self._step_one, state, action)

    def _step_one(self, state: State, action: jax.Array) -> State:
        nxt = self.env.step(state, action)
        key_reset, key_next = jax.random.split(nxt.info["rng"])
        nxt = nxt.replace(info={**nxt.info, "rng": key_next, "terminal_obs": nxt.obs})

        def fresh(s: State) -> State:
            new = _with_terminal_obs(self.env.reset(key_reset))
            keep = ("terminated", "truncated", "diverged", "success", "terminal_obs")
            info = {**new.info, **{k: s.info[k] for k in keep}}
            # reward, done and metrics describe the step that ended; state and obs restart
            return new.replace(reward=s.reward, done=s.done, metrics=s.metrics, info=info)

        return jax.lax.cond(nxt.done > 0, fresh, lambda s: s, nxt)


def _with_terminal_obs(state: State) -> State:
    return state.replace(info={**state.info, "terminal_obs": state.obs})


def rollout(
    batch_env: BatchEnv, state: State, actions: jax.Array
) -> tuple[State, dict[str, jax.Array]]:
    """Steps a fixed action sequence (T, num_envs, 7) in one scan; returns the final state and the
    stacked per-step reward, done, flags and metrics (each (T, num_envs))."""

    def body(s, a):
        s = batch_env.step(s, a)
        out = {"reward": s.reward, "done": s.done, **s.metrics}
        out.update({k: s.info[k] for k in ("terminated", "truncated", "diverged", "success")})
        out["obs"] = s.obs
        return s, out

    return jax.lax.scan(body, state, actions)
