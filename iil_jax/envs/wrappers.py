"""Batching and auto-reset over `WindowInsertionEnv` worlds.

`BatchEnv.step` steps every world, then replaces each finished world (success, drop, timeout or
divergence) by a freshly randomised one, drawn from the world's own key. The transition's
`reward`, `done` and the info flags `terminated`, `truncated`, `diverged`, `success` still describe
the step that just ended, and `info["terminal_obs"]` holds its last observation, so a replay
buffer sees correct (s, a, r, s') even across resets.

Worlds are batched with `jax.vmap` on accelerators and with `jax.lax.map` on CPU, where vmapped
MJX stepping is pathologically slow (one world at a time, each scanning its own substeps, was
~80x faster on XLA:CPU). `lax.map` also turns the reset `cond` into a real branch.

Pixels under vmap: a vmapped step computes a fresh start for every world and keeps it only where
one finished, so rendering inside the world's step would draw every world twice. Instead the
worlds step and reset without images and the batch is rendered once, from the qpos it ends with
(`WindowInsertionEnv.render_batch`, one culling decision for all). The last frames of finished
worlds (`terminal_obs`) are drawn into a few spare slots (`spare_renders`), or for the whole
batch on the rare step where more worlds finish at once.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from iil_jax.envs.config import InitialCondition
from iil_jax.envs.mjx_data import shared_leaves
from iil_jax.envs.window_insertion import State, WindowInsertionEnv
from iil_jax.pytree import where_worlds
from iil_jax.sharding import AXIS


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
        # pixels under vmap: the batch is rendered once per step (module doc)
        self._batch_images = self.batch_mode == "vmap" and env.renderer is not None
        # terminal frames drawn per step before a full pass: 1/16 of the worlds. Episodes last
        # 50-600 steps, so once they desynchronise 0.2-2% of worlds finish per step
        self.spare_renders = max(1, -(-self.num_envs // 16))

    @classmethod
    def sized(cls, env: WindowInsertionEnv, num_envs: int, exact: bool = False) -> BatchEnv:
        """`num_envs` worlds of `env`; under Warp over a copy of `env` whose contact buffer
        holds them all (`exact`: holds them and no more), use `.env` of the result to step it."""
        if env.cfg.impl == "warp" and (
            num_envs > env.cfg.num_envs or (exact and num_envs != env.cfg.num_envs)
        ):
            env = WindowInsertionEnv(dataclasses.replace(env.cfg, num_envs=num_envs))
        return cls(env, num_envs)

    def _batched(self, fn: Callable, *args):
        if self.batch_mode == "vmap":
            return jax.vmap(fn)(*args)
        return jax.lax.map(lambda a: fn(*a), args)

    def reset(self, key: jax.Array, init: InitialCondition | None = None) -> State:
        """Batched reset: one key per world; `init` (batched, leading dim num_envs) pins starts."""
        return self.reset_worlds(jax.random.split(key, self.num_envs), init)

    def reset_worlds(self, keys: jax.Array, init: InitialCondition | None = None) -> State:
        """`reset` from explicit per-world keys (num_envs,)."""
        images = not self._batch_images
        if init is None:
            state = self._batched(lambda k: self.env.reset(k, images=images), keys)
        else:
            state = self._batched(lambda k, i: self.env.reset(k, i, images), keys, init)
        return _with_terminal_obs(self._render(state))

    def step_worlds(self, state: State, action: jax.Array) -> State:
        """Steps every world once *without* auto-reset (evaluation freezes finished worlds);
        `info['terminal_obs']` stays as it was."""
        nxt = self._batched(lambda s, a: self.env.step(s, a, not self._batch_images), state, action)
        return self._render(nxt)

    def step(self, state: State, action: jax.Array) -> State:
        """Steps (num_envs,) worlds with actions (num_envs, 7), resetting finished ones."""
        if self.batch_mode == "map":
            # one world at a time: the reset is a real branch, taken only by finished worlds
            def one(s, a):
                nxt = self._step_world(s, a, images=True)
                return jax.lax.cond(nxt.done > 0, self._fresh, lambda x: x, nxt)

            return self._batched(one, state, action)
        # vmapped: every world computes a fresh start, finished ones take it. The select runs
        # outside vmap because Warp keeps its contact arrays shared by all worlds (not per world).
        images = not self._batch_images
        nxt = jax.vmap(lambda s, a: self._step_world(s, a, images))(state, action)
        fresh = jax.vmap(lambda s: self._fresh(s, images))(nxt)
        done = nxt.done > 0
        out = self._render(where_worlds(done, fresh, nxt))
        if not self._batch_images:
            return out
        frames = {c: out.obs[c] for c in self.env.renderer.cameras}
        last = self._terminal_frames(nxt.data.qpos, done, frames)
        return out.replace(info={**out.info, "terminal_obs": {**out.info["terminal_obs"], **last}})

    def _render(self, state: State) -> State:
        """Pixels under vmap: every world's images at its qpos, drawn for the batch at once."""
        if not self._batch_images:
            return state
        frames, full = self.env.render_batch(state.data.qpos)
        flag = jnp.broadcast_to(full.astype(jnp.float32), (self.num_envs,))
        metrics = {**state.metrics, "env/render_full": flag}
        return state.replace(obs={**state.obs, **frames}, metrics=metrics)

    def _terminal_frames(self, qpos: jax.Array, done: jax.Array, frames: dict) -> dict:
        """Images at the stepped `qpos` (N, nq) of the finished worlds (`done`), `frames` (the
        observation's images, the same thing for every other world) elsewhere. Up to
        `spare_renders` finished worlds are drawn in spare slots; more take a whole-batch pass."""
        n, k = self.num_envs, self.spare_renders

        def few(_):
            idx = jnp.nonzero(done, size=k, fill_value=n)[0]  # (k,), n marks an unused slot
            # unused slots draw a finished world again (its culling decision is taken anyway)
            drawn, _ = self.env.render_batch(qpos[jnp.where(idx < n, idx, idx[0])])
            return {c: frames[c].at[idx].set(drawn[c], mode="drop") for c in frames}

        def every(_):
            drawn, _ = self.env.render_batch(qpos)
            return {c: jnp.where(done[:, None, None, None], drawn[c], frames[c]) for c in frames}

        count = jnp.sum(done)
        branch = jnp.where(count == 0, 0, jnp.where(count <= k, 1, 2))
        return jax.lax.switch(branch, (lambda _: frames, few, every), None)

    def _step_world(self, state: State, action: jax.Array, images: bool) -> State:
        nxt = self.env.step(state, action, images)
        return nxt.replace(info={**nxt.info, "terminal_obs": nxt.obs})

    def _fresh(self, s: State, images: bool = True) -> State:
        """A new episode from the world's own key; reward, done, metrics and end flags stay those
        of the step that just ended."""
        key_reset, _ = jax.random.split(s.info["rng"])
        new = _with_terminal_obs(self.env.reset(key_reset, images=images))
        keep = ("terminated", "truncated", "diverged", "success", "terminal_obs")
        info = {**new.info, **{k: s.info[k] for k in keep}}
        return new.replace(reward=s.reward, done=s.done, metrics=s.metrics, info=info)


def _with_terminal_obs(state: State) -> State:
    return state.replace(info={**state.info, "terminal_obs": state.obs})


class _WrappedBatchEnv:
    """`BatchEnv`'s interface over `self.local`, each call routed through `_apply(name, *args)`."""

    local: BatchEnv
    num_envs: int

    def _apply(self, name: str, *args) -> State:
        raise NotImplementedError

    def reset(self, key: jax.Array, init: InitialCondition | None = None) -> State:
        return self.reset_worlds(jax.random.split(key, self.num_envs), init)

    def reset_worlds(self, keys: jax.Array, init: InitialCondition | None = None) -> State:
        if init is None:
            return self._apply("reset_worlds", keys)
        return self._apply("reset_worlds", keys, init)

    def step_worlds(self, state: State, action: jax.Array) -> State:
        return self._apply("step_worlds", state, action)

    def step(self, state: State, action: jax.Array) -> State:
        return self._apply("step", state, action)


class ShardedBatchEnv(_WrappedBatchEnv):
    """`BatchEnv`'s interface over worlds split across the devices of `mesh` (axis
    `sharding.AXIS`): each device resets and steps its own slice with `local`, a `BatchEnv` of
    ``num_envs / devices`` worlds (one MJX batch, or one Warp batch, per device) under
    `jax.shard_map`. A world's key, state and actions are the same as unsharded, so are its
    steps."""

    def __init__(self, local: BatchEnv, mesh: Mesh):
        self.local, self.mesh = local, mesh
        self.env = local.env
        self.num_envs = local.num_envs * mesh.size
        self.batch_mode = local.batch_mode

    def _apply(self, name: str, *args) -> State:
        spec = PartitionSpec(AXIS)
        # every input and output is split by world, so no value is claimed to be the same on
        # every device and the checks of such claims (check_vma) have nothing to check; the
        # env's own scans start from constants, which those checks would reject
        per_device = jax.shard_map(
            getattr(self.local, name), mesh=self.mesh, in_specs=spec, out_specs=spec,
            check_vma=False,
        )  # fmt: skip
        return per_device(*args)


class SeedFoldedEnv(_WrappedBatchEnv):
    """`BatchEnv`'s interface for one seed's `local.num_envs` worlds that, vmapped over a sweep's
    `num_seeds` seeds, steps all their worlds as one batch of `folded` (``num_seeds *
    local.num_envs`` worlds, seed-major): one MJX batch, or one Warp batch, for the sweep.

    Under ``impl=warp`` a vmapped seed axis cannot be stepped, as the contact buffers are shared
    by the worlds of one batch; folded, every seed's worlds are worlds of one batch. Each world
    keeps its own key, state and actions, so its steps are those it takes in a run alone. Called
    outside a seed vmap (one seed), it is `local`."""

    def __init__(self, local: Any, folded: Any, num_seeds: int):
        if folded.num_envs != local.num_envs * num_seeds:
            raise ValueError(
                f"folded batch of {folded.num_envs} worlds for {num_seeds} seeds of "
                f"{local.num_envs}: need {local.num_envs * num_seeds}"
            )
        if local.env.cfg.impl == "warp" and local.env.cfg.num_envs != local.num_envs:
            # the seeds' contact buffers are laid end to end as the folded batch's
            raise ValueError(
                f"a seed's {local.num_envs} worlds over a Warp contact buffer for "
                f"{local.env.cfg.num_envs}: build it with BatchEnv.sized(env, n, exact=True)"
            )
        self.local, self.folded, self.num_seeds = local, folded, num_seeds
        self.env = local.env
        self.num_envs = local.num_envs
        self.batch_mode = local.batch_mode

    @functools.cached_property
    def _templates(self) -> tuple[State, State]:
        """Shapes of one seed's state and of the folded batch's (``jax.eval_shape``). Under
        Warp their static fields differ (the contact buffer's size), so the folded state is
        rebuilt in the folded structure rather than reshaped in place."""
        local = jax.eval_shape(self.local.reset, jax.random.key(0))
        return local, jax.eval_shape(self.folded.reset, jax.random.key(0))

    def _apply(self, name: str, *args) -> State:
        local_fn, folded_fn = getattr(self.local, name), getattr(self.folded, name)
        seeds = self.num_seeds

        @jax.custom_batching.custom_vmap
        def call(*a):
            return local_fn(*a)

        @call.def_vmap
        def per_seed(axis_size, in_batched, *a):
            if axis_size != seeds:
                raise ValueError(
                    f"SeedFoldedEnv.{name} vmapped over {axis_size}, built for {seeds} seeds"
                )
            local_t, folded_t = self._templates
            a = [
                jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (seeds, *x.shape)), x, b)
                for x, b in zip(a, in_batched, strict=True)
            ]
            flat = [_fold_state(x, folded_t) if isinstance(x, State) else _fold_tree(x) for x in a]
            shared = shared_leaves(local_t)
            out = _unfold_state(folded_fn(*flat), local_t, shared, seeds)
            # Warp's shared buffers leave unbatched: vmap hands them out of its scope as they
            # are, so a batched one would escape it as a tracer
            return out, jax.tree.map(lambda s: not s, shared)

        return call(*args)


def _fold_tree(tree: Any) -> Any:
    """Leaves ``[S, n, ...]`` -> ``[S * n, ...]`` (seed-major)."""
    return jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), tree)


def _copies(big: tuple[int, ...], one: tuple[int, ...], seeds: int) -> int:
    """How many copies of a leaf of shape `one` the folded leaf of shape `big` holds end to end,
    where those are fewer than the seeds and divide them (one per device of a mesh), else 0."""
    if not one or big[1:] != one[1:] or one[0] == 0 or big[0] % one[0]:
        return 0
    n = big[0] // one[0]
    return n if 1 < n < seeds and seeds % n == 0 else 0


def _fold_state(state: State, folded: State) -> State:
    """The seeds' states (leaves ``[S, ...]``) as one state of the folded batch, in the structure
    of `folded` (its shapes): a leaf of every world, or of Warp's contact buffer sized for the
    worlds, is laid out seed-major; a leaf of one fixed size (Warp's contact counter, per-step
    scratch) is taken from the first seed, or on a mesh of D devices, whose folded batch holds
    one per device, from the first seed of each device's (the seeds are split in D runs)."""

    def fold(x, t):
        if x.ndim >= 2 and t.shape == (x.shape[0] * x.shape[1], *x.shape[2:]):
            return x.reshape(t.shape)
        if t.shape == x.shape[1:]:
            return x[0]
        if devices := _copies(t.shape, x.shape[1:], x.shape[0]):
            return x[:: x.shape[0] // devices].reshape(t.shape)
        raise ValueError(f"cannot fold a state leaf {x.shape} into the folded batch's {t.shape}")

    leaves, _ = jax.tree.flatten(state)
    want, treedef = jax.tree.flatten(folded)
    return jax.tree.unflatten(treedef, [fold(x, t) for x, t in zip(leaves, want, strict=True)])


def _unfold_state(state: State, local: State, shared: Any, seeds: int) -> State:
    """The inverse of `_fold_state`: the folded batch's state as ``[S, ...]`` states in the
    structure of `local` (one seed's shapes); a fixed-size leaf is given to every seed. A leaf
    of Warp's shared buffers (`shared`, per-step scratch) stays unbatched, in one seed's shape:
    its first seed's part, or itself where the sizes agree. On a mesh a fixed-size leaf held
    once per device goes to each of that device's seeds."""

    def unfold(y, t, s):
        if t.ndim >= 1 and y.shape == (seeds * t.shape[0], *t.shape[1:]):
            y = y.reshape((seeds, *t.shape))
            return y[0] if s else y
        if y.shape == t.shape:
            return y if s else jnp.broadcast_to(y, (seeds, *t.shape))
        if devices := _copies(y.shape, t.shape, seeds):
            y = y.reshape((devices, *t.shape))
            return y[0] if s else jnp.repeat(y, seeds // devices, axis=0)
        raise ValueError(f"cannot unfold a state leaf {y.shape} into one seed's {t.shape}")

    leaves, _ = jax.tree.flatten(state)
    want, treedef = jax.tree.flatten(local)
    flags = jax.tree.leaves(shared)
    return jax.tree.unflatten(
        treedef, [unfold(y, t, s) for y, t, s in zip(leaves, want, flags, strict=True)]
    )
