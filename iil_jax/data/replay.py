"""On-device replay buffer as pure functions over a pytree, with action-chunk sampling.

Layout
------
The buffer is filled by ``B`` vectorised environments stepping in lockstep, so every field is
stored time-major per environment: ``[rows, B, ...]`` with ``rows = capacity // B``. Slot
``[i, e]`` is environment ``e``'s transition written by the ``i``-th insert (mod ``rows``), and
"the next step of the same env" is simply ``[i + 1, e]``. All environments share one write head
(``ptr``), one fill level (``size``) and one per-row insertion stamp.

Transitions
-----------
A transition is a dict (:func:`transition` builds one) with leading axis ``B``, keyed as the
sampled batches are:

* ``observations``: dict pytree, the observation the action was chosen from (e.g.
  ``{'state': f32[B, D]}`` or ``{'proprio': f32[B, 18], 'wrist': u8[B, 128, 128, 3], ...}``).
* ``actions f32[B, A]``, ``rewards f32[B]``, ``terminated bool[B]`` (success / true end: no
  bootstrap), ``truncated bool[B]`` (time-out: bootstrap), ``intervened bool[B]``.
* ``next_observations``: same pytree as ``observations``, the observation *after* the step and
  before any auto-reset. Required, but only stored where the episode ended
  (``terminated | truncated``); see below.

Next observations are not stored twice
--------------------------------------
Inside an episode the successor of slot ``[i, e]`` is the observation stored at ``[i + 1, e]``.
With auto-reset environments the slot after an episode's last step holds the *reset*
observation of the next episode, so the true final observation is lost. It is kept in a small
per-env ring of "final frames" ``final_obs [final_capacity, B, ...]`` that is written only when an
episode ends; each row records which final frame it owns, and the final frame records the stamp
of its owner row. If the ring wrapped and overwrote a frame before its row was evicted, the
sampler reports ``next_valid = 0`` for chunks that would need it, and learners drop them, instead of
bootstrapping from a wrong image. With ``final_capacity >= rows / mean_episode_length`` this
never happens. Images therefore live once in ``observations`` plus once per *episode* in the ring.

Offline and online buffers
--------------------------
Stage III trains on 50 % demo (offline) and 50 % online samples (:func:`sample_mixed`).
Installer-intervened transitions are stored once, in the online buffer with
``intervened=True``; the HIL-SERL-style option of :func:`sample_mixed` also draws them into the
offline half.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax import sharding
from iil_jax.pytree import where_worlds

Transition = dict[str, Any]
Batch = dict[str, Any]

STORED_FIELDS = ("observations", "actions", "rewards", "terminated", "truncated", "intervened")


def transition(
    observations: Any,
    actions: jax.Array,
    rewards: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    intervened: jax.Array,
    next_observations: Any,
) -> Transition:
    """One lockstep step of ``B`` transitions (leaves ``[B, ...]``; see the module doc), the one
    constructor every producer (collection, demonstrations, recorded sets) goes through."""
    return {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "terminated": terminated,
        "truncated": truncated,
        "intervened": intervened,
        "next_observations": next_observations,
    }


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of per-step transitions, ``[rows, B, ...]`` per field (see module doc)."""

    data: dict[str, Any]  # STORED_FIELDS, each leaf [rows, B, ...]
    final_index: jax.Array  # int32[rows, B]: slot in the final-frame ring owned by this row
    stamp: jax.Array  # int32[rows]: insertion count of the row, identifies it across wraps
    final_obs: Any  # obs pytree, leaves [final_capacity, B, ...]
    final_owner: jax.Array  # int32[final_capacity, B]: stamp of the row that wrote the frame
    final_ptr: jax.Array  # int32[B]: next final-frame slot per env
    ptr: jax.Array  # int32[]: next row to write
    size: jax.Array  # int32[]: rows filled (<= rows)
    count: jax.Array  # int32[]: rows ever written (the next stamp)

    @property
    def rows(self) -> int:
        """Rows per environment (static)."""
        return self.stamp.shape[0]

    @property
    def num_envs(self) -> int:
        """Number of lockstep environments ``B`` (static)."""
        return self.final_ptr.shape[0]

    @property
    def final_capacity(self) -> int:
        """Final-frame ring length per environment (static)."""
        return self.final_owner.shape[0]


def buffer_specs(buffer: ReplayBuffer) -> ReplayBuffer:
    """The buffer's `PartitionSpec`s when its env columns are split over a mesh
    (`iil_jax.sharding`): each device holds the rows and final frames of its own worlds."""
    column, world = sharding.split(1), sharding.split(0)
    per_column = lambda tree: jax.tree.map(lambda _: column, tree)
    return buffer.replace(
        data=per_column(buffer.data),
        final_index=column,
        stamp=sharding.REPLICATED,
        final_obs=per_column(buffer.final_obs),
        final_owner=column,
        final_ptr=world,
        ptr=sharding.REPLICATED,
        size=sharding.REPLICATED,
        count=sharding.REPLICATED,
    )


def _has_uint8(tree: Any) -> bool:
    return any(jnp.asarray(x).dtype == jnp.uint8 for x in jax.tree.leaves(tree))


def init(
    example_transition: Transition, capacity: int, final_capacity: int | None = None
) -> ReplayBuffer:
    """Allocate an empty buffer.

    Args:
      example_transition: a batch of ``B`` transitions (leading axis ``B``), used for shapes and
        dtypes only (uint8 images stay uint8).
      capacity: total transitions across all environments; ``rows = capacity // B``.
      final_capacity: final frames kept per env. Default: ``rows`` for image-free observations
        (cheap, never stale) and ``max(8, rows // 32)`` with images (episodes here last
        ~100-600 steps, so this covers any mean episode length above 32 steps).
    """
    num_envs = int(jnp.shape(example_transition["rewards"])[0])
    rows = capacity // num_envs
    if rows < 2:
        raise ValueError(f"capacity={capacity} gives {rows} rows for {num_envs} envs; need >= 2")
    obs = example_transition["observations"]
    if final_capacity is None:
        final_capacity = max(8, rows // 32) if _has_uint8(obs) else rows
    if final_capacity < 1:
        raise ValueError(f"final_capacity must be >= 1, got {final_capacity}")

    def alloc(x: Any, length: int) -> jax.Array:
        x = jnp.asarray(x)
        return jnp.zeros((length, *x.shape), x.dtype)

    data = {
        name: jax.tree.map(lambda x: alloc(x, rows), example_transition[name])
        for name in STORED_FIELDS
    }
    data["terminated"] = data["terminated"].astype(bool)
    data["truncated"] = data["truncated"].astype(bool)
    data["intervened"] = data["intervened"].astype(bool)
    return ReplayBuffer(
        data=data,
        final_index=jnp.zeros((rows, num_envs), jnp.int32),
        stamp=jnp.full((rows,), -1, jnp.int32),
        final_obs=jax.tree.map(lambda x: alloc(x, final_capacity), obs),
        final_owner=jnp.full((final_capacity, num_envs), -1, jnp.int32),
        final_ptr=jnp.zeros((num_envs,), jnp.int32),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),
    )


def insert(
    buffer: ReplayBuffer, transitions: Transition, next_valid: jax.Array | None = None
) -> ReplayBuffer:
    """Write one lockstep step of ``B`` transitions (leaves ``[B, ...]``) at the write head.

    ``next_valid bool[B]`` (default all true) marks steps whose ``next_observations`` must
    never be bootstrapped from, e.g. a simulation that diverged: such an episode end writes no
    final frame, so every chunk ending there samples ``next_valid = 0`` and the critic drops
    it."""
    row, stamp = buffer.ptr, buffer.count
    done = jnp.logical_or(transitions["terminated"], transitions["truncated"])  # [B]
    writes = done if next_valid is None else done & next_valid
    envs = jnp.arange(buffer.num_envs)
    slot = buffer.final_ptr  # [B]

    if "next_observations" not in transitions:
        raise KeyError(
            "transitions need 'next_observations' (the observation after the step, before any "
            "auto-reset); it is stored only where the episode ended"
        )
    # Final frames: write only where an episode ended; elsewhere rewrite the old value.
    next_obs = transitions["next_observations"]

    def write_final(store: jax.Array, x: jax.Array) -> jax.Array:
        old = store[slot, envs]
        mask = writes.reshape(writes.shape + (1,) * (x.ndim - 1))
        return store.at[slot, envs].set(jnp.where(mask, x.astype(store.dtype), old))

    final_obs = jax.tree.map(write_final, buffer.final_obs, next_obs)
    final_owner = buffer.final_owner.at[slot, envs].set(
        jnp.where(writes, stamp, buffer.final_owner[slot, envs])
    )
    final_ptr = jnp.where(writes, (slot + 1) % buffer.final_capacity, slot)

    data = {
        name: jax.tree.map(
            lambda store, x: store.at[row].set(jnp.asarray(x).astype(store.dtype)),
            buffer.data[name],
            transitions[name],
        )
        for name in STORED_FIELDS
    }
    return buffer.replace(
        data=data,
        final_index=buffer.final_index.at[row].set(slot),
        stamp=buffer.stamp.at[row].set(stamp),
        final_obs=final_obs,
        final_owner=final_owner,
        final_ptr=final_ptr.astype(jnp.int32),
        ptr=(row + 1) % buffer.rows,
        size=jnp.minimum(buffer.size + 1, buffer.rows),
        count=stamp + 1,
    )


def insert_sequence(
    buffer: ReplayBuffer, transitions: Transition, next_valid: jax.Array | None = None
) -> ReplayBuffer:
    """Insert ``T`` lockstep steps at once (leaves ``[T, B, ...]``), e.g. a batch of demos;
    ``next_valid bool[T, B]`` as in `insert`."""
    if next_valid is None:
        next_valid = jnp.ones(transitions["terminated"].shape, bool)

    def body(buf: ReplayBuffer, step: tuple[Transition, jax.Array]) -> tuple[ReplayBuffer, None]:
        return insert(buf, *step), None

    buffer, _ = jax.lax.scan(body, buffer, (transitions, next_valid))
    return buffer


def from_episodes(
    transitions: Transition, num_episodes: int, next_valid: jax.Array | None = None
) -> tuple[ReplayBuffer, jax.Array]:
    """A static buffer holding the first ``num_episodes`` episodes of lockstep records (leaves
    ``[T, B, ...]``, with ``next_observations``), dealt round-robin over envs: each env's first
    episode, then each env's second, ... (so ``B`` demo worlds give ``num_episodes``
    demonstrations, not one per world per reset).

    The buffer has one env column holding the episodes one after another (env 0's in time
    order, then env 1's, ...), and its size is the number of steps kept: the rest of the
    records fill the rows behind it, never sampled, with their episode ends cleared so that
    they write no final frames. ``next_valid bool[T, B]`` as in `insert` (a diverged demo
    world's last step). Returns (buffer, keep ``bool[T, B]``: the steps it holds).
    """
    done = (transitions["terminated"] > 0) | (transitions["truncated"] > 0)  # [T, B]
    t, b = done.shape
    episode = jnp.cumsum(done, axis=0) - done  # which of its env's episodes a step is in
    keep = episode * b + jnp.arange(b) < num_episodes
    order = jnp.argsort(~keep.T.reshape(-1), stable=True)  # kept steps first, env-major
    kept = keep.T.reshape(-1)[order]

    def stream(x: jax.Array) -> jax.Array:
        return jnp.swapaxes(x, 0, 1).reshape(t * b, *x.shape[2:])[order][:, None]

    flat = jax.tree.map(stream, transitions)
    for name in ("terminated", "truncated"):
        flat[name] = jnp.where(kept[:, None], flat[name], jnp.zeros_like(flat[name]))
    buffer = init(jax.tree.map(lambda x: x[0], flat), t * b, final_capacity=num_episodes)
    if next_valid is not None:
        next_valid = stream(next_valid)
    buffer = insert_sequence(buffer, flat, next_valid)
    size = jnp.sum(keep).astype(jnp.int32)
    return buffer.replace(ptr=size % buffer.rows, size=size), keep


def gather_chunks(
    buffer: ReplayBuffer, ages: jax.Array, envs: jax.Array, horizon: int, gamma: float
) -> Batch:
    """Chunks starting ``ages`` rows before the newest row of env ``envs`` (both ``int[N]``).

    Returns a dict (``N`` = batch, ``h`` = horizon, ``A`` = action dim):

    * ``observations``: obs pytree at ``t``.
    * ``actions [N, h*A]``: ``a_t .. a_{t+h-1}`` flattened step-major. Steps with ``valid = 0``
      hold whatever the slot contains (the next episode's actions, or stale data); mask them.
    * ``rewards [N, h]``: per-step rewards, zero where not valid.
    * ``valid [N, h]``: 1 where step ``t+k`` is stored *and* still in ``t``'s episode, i.e. no
      episode end (terminated or truncated) at ``t .. t+k-1``. ``valid[:, 0] = 0`` only for an
      empty buffer.
    * ``masks [N, h]``: ``1 - terminated`` accumulated over valid steps (0 from a success on).
    * ``returns [N]``: ``sum_k gamma^k r_{t+k} valid_k``.
    * ``next_observations``: obs at ``t+h``, or the episode's final observation if it ended inside
      the chunk.
    * ``next_valid [N]``: 1 where the TD target is computable: the chunk terminated (nothing to
      bootstrap), or ``next_observations`` is the true successor (not unwritten, not stale).
    * ``bootstrap [N]``: ``valid[:, -1] * masks[:, -1] * next_valid``: the target adds
      ``gamma^h Q(next)``. A time-out at the chunk's last step bootstraps; a success does not.
    * ``intervened [N, h]``: installer flags, zero where not valid.
    """
    rows = buffer.rows
    steps = jnp.arange(horizon)
    newest = (buffer.ptr - 1) % rows
    start = (newest - ages) % rows  # [N]
    chunk_rows = (start[:, None] + steps) % rows  # [N, h]
    env_col = envs[:, None]
    nonempty = buffer.size > 0
    stored = ((ages[:, None] - steps) >= 0) & nonempty  # row t+k already written after t

    def step_field(name: str) -> jax.Array:
        return buffer.data[name][chunk_rows, env_col]

    terminated = step_field("terminated") & stored
    truncated = step_field("truncated") & stored
    done = terminated | truncated
    done_before = (jnp.cumsum(done, axis=1) - done) > 0  # any end strictly before step k
    valid = stored & ~done_before
    terminated = terminated & valid
    masks = 1.0 - jnp.cumsum(terminated, axis=1).clip(max=1)
    rewards = step_field("rewards") * valid
    returns = jnp.sum(rewards * gamma ** steps.astype(rewards.dtype), axis=1)

    # The episode end inside the chunk, if any (at most one valid done per chunk).
    end_here = done & valid
    ended = jnp.any(end_here, axis=1)
    end_row = jnp.take_along_axis(chunk_rows, jnp.argmax(end_here, axis=1)[:, None], axis=1)[:, 0]
    final_slot = buffer.final_index[end_row, envs]
    final_ok = buffer.final_owner[final_slot, envs] == buffer.stamp[end_row]
    next_row = (start + horizon) % rows
    next_stored = (ages >= horizon) & nonempty
    chunk_terminated = jnp.any(terminated, axis=1)

    def pick_next(store: jax.Array, final_store: jax.Array) -> jax.Array:
        from_row = store[next_row, envs]
        from_final = final_store[final_slot, envs]
        cond = ended.reshape(ended.shape + (1,) * (from_row.ndim - 1))
        return jnp.where(cond, from_final, from_row)

    next_observations = jax.tree.map(pick_next, buffer.data["observations"], buffer.final_obs)
    next_valid = jnp.where(ended, final_ok | chunk_terminated, next_stored)

    valid_f = valid.astype(jnp.float32)
    next_valid_f = next_valid.astype(jnp.float32)
    actions = buffer.data["actions"][chunk_rows, env_col]  # [N, h, A]
    return {
        "observations": jax.tree.map(lambda x: x[start, envs], buffer.data["observations"]),
        "actions": actions.reshape(actions.shape[0], -1),
        "rewards": rewards,
        "valid": valid_f,
        "masks": masks.astype(jnp.float32),
        "returns": returns,
        "next_observations": next_observations,
        "next_valid": next_valid_f,
        "bootstrap": valid_f[:, -1] * masks[:, -1] * next_valid_f,
        "intervened": (step_field("intervened") & valid).astype(jnp.float32),
    }


def sample_chunks(
    buffer: ReplayBuffer, key: jax.Array, batch_size: int, horizon: int, gamma: float
) -> Batch:
    """Sample ``batch_size`` chunks of ``horizon`` steps uniformly over stored transitions.

    Every stored row may start a chunk; the newest ``horizon`` rows of an unfinished episode
    come back with trailing ``valid = 0`` / ``next_valid = 0`` (learners weight them out), which
    lets a static demo buffer still serve its final steps. See :func:`gather_chunks` for fields.
    """
    key_age, key_env = jax.random.split(key)
    ages = jax.random.randint(key_age, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    envs = jax.random.randint(key_env, (batch_size,), 0, buffer.num_envs)
    return gather_chunks(buffer, ages, envs, horizon, gamma)


def sample_flagged(
    buffer: ReplayBuffer,
    key: jax.Array,
    batch_size: int,
    horizon: int,
    gamma: float,
    flag: str = "intervened",
) -> tuple[Batch, jax.Array]:
    """Chunks starting uniformly at the stored slots whose boolean field `flag` is set.

    Returns ``(batch, count)`` with ``count int[]`` the number of flagged slots; with none, the
    batch is all ``valid = 0``. One cumulative sum over ``rows * B`` slots and a binary search per
    sample: O(capacity) per call, a fraction of a millisecond on a GPU for millions of slots."""
    rows, b = buffer.rows, buffer.num_envs
    age_of_row = (buffer.ptr - 1 - jnp.arange(rows)) % rows
    filled = age_of_row < buffer.size
    flagged = (buffer.data[flag] & filled[:, None]).reshape(-1)
    cdf = jnp.cumsum(flagged.astype(jnp.int32))
    count = cdf[-1]
    pick = jax.random.randint(key, (batch_size,), 0, jnp.maximum(count, 1))
    slot = jnp.clip(jnp.searchsorted(cdf, pick, side="right"), 0, rows * b - 1)
    batch = gather_chunks(buffer, age_of_row[slot // b], slot % b, horizon, gamma)
    none = count == 0
    for name in ("valid", "next_valid", "bootstrap", "intervened"):
        batch[name] = jnp.where(none, 0.0, batch[name])
    return batch, count


def sample_mixed(
    offline: ReplayBuffer,
    online: ReplayBuffer,
    key: jax.Array,
    batch_size: int,
    horizon: int,
    gamma: float,
    interventions_offline: bool = False,
) -> Batch:
    """50 % offline and 50 % online chunks, concatenated in that order.

    The offline half is the demonstrations (the paper: takeovers are appended to the online
    buffer only) or, with `interventions_offline` (HIL-SERL-style), the demonstrations plus the
    installer's takeovers. Takeovers are not copied: they are
    drawn from the online buffer's intervened slots, each offline row from them with probability
    ``takeovers / (takeovers + demo transitions)``, i.e. uniformly over the union.

    Both buffers must hold the same observation structure. An empty online buffer yields
    ``valid = 0`` rows for its half, which every learner loss weights out.
    """
    key_offline, key_online, key_flagged, key_pick = jax.random.split(key, 4)
    n_offline = batch_size // 2
    part_offline = sample_chunks(offline, key_offline, n_offline, horizon, gamma)
    if interventions_offline:
        takeovers, count = sample_flagged(online, key_flagged, n_offline, horizon, gamma)
        demos = offline.size * offline.num_envs
        p = count / jnp.maximum(count + demos, 1)
        pick = jax.random.uniform(key_pick, (n_offline,)) < p
        part_offline = where_worlds(pick, takeovers, part_offline)
    part_online = sample_chunks(online, key_online, batch_size - n_offline, horizon, gamma)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), part_offline, part_online)
