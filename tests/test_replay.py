"""Replay buffer: ring layout, chunk sampling against a plain Python loop, mixing, images."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.data import replay


def make_history(num_envs: int, steps: int, seed: int, p_term: float = 0.1, p_trunc: float = 0.08):
    """Random lockstep history with episode ends. obs['state'] = [time, env, episode];
    a final observation is [time + 0.5, env, episode] so it can't be confused with a reset obs."""
    rng = np.random.default_rng(seed)
    term = rng.random((steps, num_envs)) < p_term
    trunc = (rng.random((steps, num_envs)) < p_trunc) & ~term
    episode = np.zeros((steps, num_envs), np.int64)
    for t in range(1, steps):
        episode[t] = episode[t - 1] + (term[t - 1] | trunc[t - 1])
    time = np.broadcast_to(np.arange(steps)[:, None], (steps, num_envs)).astype(np.float32)
    env = np.broadcast_to(np.arange(num_envs)[None], (steps, num_envs)).astype(np.float32)
    obs = np.stack([time, env, episode.astype(np.float32)], -1)
    next_obs = obs.copy()
    next_obs[..., 0] += 0.5
    return {
        "observations": {"state": obs},
        "actions": np.stack([time, episode.astype(np.float32)], -1),
        "rewards": rng.normal(size=(steps, num_envs)).astype(np.float32),
        "terminated": term,
        "truncated": trunc,
        "intervened": rng.random((steps, num_envs)) < 0.3,
        "next_observations": {"state": next_obs},
    }


def step_of(history, t):
    return jax.tree.map(lambda x: jnp.asarray(x[t]), history)


def fill(history, capacity, final_capacity=None):
    buffer = replay.init(step_of(history, 0), capacity, final_capacity)
    insert = jax.jit(replay.insert)
    for t in range(history["rewards"].shape[0]):
        buffer = insert(buffer, step_of(history, t))
    return buffer


def reference_chunk(history, env, t, horizon, gamma, rows, final_capacity):
    """Plain-Python chunk starting at absolute time t of env (the spec the sampler must meet)."""
    total = history["rewards"].shape[0]
    term, trunc = history["terminated"][:, env], history["truncated"][:, env]
    ends = [i for i in range(total) if term[i] or trunc[i]]
    out = {"valid": [], "masks": [], "rewards": [], "actions": [], "intervened": []}
    ended, terminated, end_time, ret = False, False, None, 0.0
    for k in range(horizon):
        i = t + k
        valid = (i < total) and not ended
        if valid:
            r = float(history["rewards"][i, env])
            ret += gamma**k * r
            terminated = terminated or bool(term[i])
            if term[i] or trunc[i]:
                ended, end_time = True, i
        out["valid"].append(float(valid))
        out["masks"].append(0.0 if terminated else 1.0)
        out["rewards"].append(r if valid else 0.0)
        out["actions"].append(history["actions"][i, env] if valid else None)
        out["intervened"].append(float(valid and history["intervened"][i, env]))
    out["returns"] = ret
    if ended:
        survives = end_time in ends[-final_capacity:]
        out["next_valid"] = float(terminated or survives)
        out["next_observations"] = (
            history["next_observations"]["state"][end_time, env] if survives else None
        )
    elif t + horizon < total:
        out["next_valid"], out["next_observations"] = (
            1.0,
            history["observations"]["state"][t + horizon, env],
        )
    else:
        out["next_valid"], out["next_observations"] = 0.0, None
    out["bootstrap"] = out["valid"][-1] * out["masks"][-1] * out["next_valid"]
    return out


@pytest.mark.parametrize(("horizon", "final_capacity"), [(4, 2), (1, 3), (6, None)])
def test_chunks_match_python_loop(horizon, final_capacity):
    num_envs, rows, steps, gamma = 4, 20, 45, 0.9
    history = make_history(num_envs, steps, seed=horizon)
    buffer = fill(history, num_envs * rows, final_capacity)
    f_cap = buffer.final_capacity
    ages, envs = np.meshgrid(np.arange(rows), np.arange(num_envs), indexing="ij")
    ages, envs = ages.ravel(), envs.ravel()
    gather = jax.jit(replay.gather_chunks, static_argnums=(3, 4))
    batch = jax.tree.map(
        np.asarray, gather(buffer, jnp.asarray(ages), jnp.asarray(envs), horizon, gamma)
    )
    assert batch["actions"].shape == (ages.size, horizon * 2)
    saw = {"end_inside": 0, "terminated": 0, "truncated_bootstrap": 0, "stale": 0}
    for n, (age, env) in enumerate(zip(ages, envs, strict=True)):
        t = steps - 1 - age
        ref = reference_chunk(history, env, t, horizon, gamma, rows, f_cap)
        np.testing.assert_allclose(
            batch["observations"]["state"][n], history["observations"]["state"][t, env]
        )
        for key in ("valid", "masks", "rewards", "intervened"):
            np.testing.assert_allclose(batch[key][n], ref[key], atol=1e-6, err_msg=key)
        for key in ("returns", "next_valid", "bootstrap"):
            np.testing.assert_allclose(batch[key][n], ref[key], atol=1e-5, err_msg=key)
        chunk = batch["actions"][n].reshape(horizon, 2)
        for k, action in enumerate(ref["actions"]):
            if action is not None:
                np.testing.assert_allclose(chunk[k], action)
        if ref["next_observations"] is not None:
            np.testing.assert_allclose(
                batch["next_observations"]["state"][n], ref["next_observations"]
            )
        saw["end_inside"] += ref["valid"][-1] == 0 and t + horizon <= steps
        saw["terminated"] += ref["masks"][-1] == 0
        saw["truncated_bootstrap"] += (
            ref["bootstrap"] == 1
            and ref["next_observations"] is not None
            and (ref["next_observations"][0] % 1 == 0.5)
        )
        saw["stale"] += ref["next_valid"] == 0 and t + horizon < steps
    # The random history must actually exercise the interesting cases.
    assert saw["terminated"] > 0
    assert saw["truncated_bootstrap"] > 0
    if horizon > 1:
        assert saw["end_inside"] > 0
    if final_capacity == 2:
        assert saw["stale"] > 0


def test_insert_wraps_around():
    num_envs, rows, steps = 2, 5, 12
    history = make_history(num_envs, steps, seed=0)
    buffer = fill(history, num_envs * rows)
    assert int(buffer.size) == rows and int(buffer.ptr) == steps % rows
    assert int(buffer.count) == steps
    for age in range(rows):
        row = (steps - 1 - age) % rows
        np.testing.assert_allclose(
            buffer.data["observations"]["state"][row],
            history["observations"]["state"][steps - 1 - age],
        )
        assert int(buffer.stamp[row]) == steps - 1 - age


def test_insert_sequence_equals_repeated_insert():
    history = make_history(2, 7, seed=1)
    one_by_one = fill(history, 2 * 4)
    at_once = replay.insert_sequence(replay.init(step_of(history, 0), 2 * 4), history)
    chex.assert_trees_all_equal(one_by_one, at_once)


def test_sampling_never_crosses_episodes_unmarked():
    horizon = 5
    history = make_history(4, 60, seed=2)
    buffer = fill(history, 4 * 32)
    sample = jax.jit(replay.sample_chunks, static_argnums=(2, 3, 4))
    for seed in range(5):
        batch = sample(buffer, jax.random.key(seed), 64, horizon, 0.99)
        chunk = np.asarray(batch["actions"]).reshape(64, horizon, 2)
        time, episode, valid = chunk[..., 0], chunk[..., 1], np.asarray(batch["valid"])
        assert np.all(valid[:, 0] == 1)
        same_episode = episode == episode[:, :1]
        consecutive = time == time[:, :1] + np.arange(horizon)
        assert np.all(same_episode[valid == 1]) and np.all(consecutive[valid == 1])
        # Once invalid, always invalid (a chunk never re-enters an episode).
        assert np.all(np.diff(valid, axis=1) <= 0)
        start_episode = np.asarray(batch["observations"]["state"])[:, 2]
        np.testing.assert_allclose(episode[:, 0], start_episode)


def test_uint8_images_stored_once():
    num_envs, capacity, size = 2, 2 * 64, 16
    example = {
        "observations": {
            "proprio": jnp.zeros((num_envs, 18)),
            "wrist": jnp.zeros((num_envs, size, size, 3), jnp.uint8),
            "side": jnp.zeros((num_envs, size, size, 3), jnp.uint8),
        },
        "actions": jnp.zeros((num_envs, 7)),
        "rewards": jnp.zeros(num_envs),
        "terminated": jnp.zeros(num_envs, bool),
        "truncated": jnp.zeros(num_envs, bool),
        "intervened": jnp.zeros(num_envs, bool),
    }
    example["next_observations"] = example["observations"]
    buffer = replay.init(example, capacity)
    image_bytes = num_envs * size * size * 3
    leaves = [x for x in jax.tree.leaves(buffer) if x.dtype == jnp.uint8]
    assert all(x.shape[-3:] == (size, size, 3) for x in leaves)
    total = sum(x.size for x in leaves)
    rows = capacity // num_envs
    # Two cameras, each stored once per row plus the small final-frame ring.
    assert total == 2 * image_bytes * (rows + buffer.final_capacity)
    assert buffer.final_capacity == 8 < rows
    assert buffer.data["observations"]["wrist"].dtype == jnp.uint8

    # The next observation inside an episode is read from the following slot.
    insert = jax.jit(replay.insert)
    for t in range(5):
        step = dict(example)
        pixel = jnp.full((num_envs, size, size, 3), t, jnp.uint8)
        step["observations"] = {**example["observations"], "wrist": pixel, "side": pixel + 100}
        buffer = insert(buffer, step)
    gather = jax.jit(replay.gather_chunks, static_argnums=(3, 4))
    batch = gather(buffer, jnp.array([4, 3]), jnp.array([0, 1]), 2, 0.99)
    assert batch["observations"]["wrist"].dtype == jnp.uint8
    np.testing.assert_array_equal(batch["next_observations"]["wrist"][:, 0, 0, 0], [2, 3])
    np.testing.assert_array_equal(batch["next_observations"]["side"][:, 0, 0, 0], [102, 103])
    np.testing.assert_array_equal(batch["next_valid"], [1, 1])


def test_sample_mixed_half_and_half():
    history = make_history(2, 10, seed=3)
    offline = fill(history, 2 * 16)
    # online floats all <= -1, offline ones >= 0: every row tells which half it came from
    online_history = jax.tree.map(lambda x: -x - 1 if x.dtype == np.float32 else x, history)
    online = fill(online_history, 2 * 16)
    # the online history has takeovers; leave them out of the offline half here
    mixed = jax.jit(replay.sample_mixed, static_argnums=(3, 4, 5, 6))
    batch = mixed(offline, online, jax.random.key(0), 10, 3, 0.99, False)
    env_col = np.asarray(batch["observations"]["state"])[:, 1]
    time_col = np.asarray(batch["observations"]["state"])[:, 0]
    assert batch["actions"].shape == (10, 6)
    assert np.all(time_col[:5] >= 0) and np.all(env_col[:5] >= 0)
    assert np.all(time_col[5:] <= -1) and np.all(env_col[5:] <= -1)
    # Odd sizes: the online half takes the extra sample.
    odd = mixed(offline, online, jax.random.key(1), 7, 3, 0.99, False)
    assert odd["valid"].shape == (7, 3)
    time_col = np.asarray(odd["observations"]["state"])[:, 0]
    assert np.all(time_col[:3] >= 0) and np.all(time_col[3:] <= -1)


def test_empty_buffer_samples_are_invalid():
    history = make_history(2, 3, seed=4)
    empty = replay.init(step_of(history, 0), 2 * 8)
    sample = jax.jit(replay.sample_chunks, static_argnums=(2, 3, 4))
    batch = sample(empty, jax.random.key(0), 8, 3, 0.99)
    assert float(batch["valid"].sum()) == 0.0
    assert float(batch["next_valid"].sum()) == 0.0


def test_insert_and_sample_trace_once():
    history = make_history(2, 12, seed=5)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def insert_and_sample(buffer, step, key):
        buffer = replay.insert(buffer, step)
        return buffer, replay.sample_chunks(buffer, key, 8, 3, 0.99)

    buffer = replay.init(step_of(history, 0), 2 * 6)
    for t in range(12):
        buffer, batch = insert_and_sample(buffer, step_of(history, t), jax.random.key(t))
    chex.assert_tree_all_finite(batch)


def test_insert_requires_next_obs():
    history = make_history(2, 3, seed=6)
    buffer = replay.init(step_of(history, 0), 2 * 4)
    step = {k: v for k, v in step_of(history, 0).items() if k != "next_observations"}
    with pytest.raises(KeyError, match="next_observations"):
        replay.insert(buffer, step)


def test_a_step_marked_invalid_is_never_bootstrapped_from():
    """A diverged step (next_valid=False) ends its episode without a final frame: every chunk
    ending there reports next_valid = 0, so no TD target uses the diverged state."""
    b, horizon = 2, 3
    step = {
        "observations": {"state": jnp.zeros((b, 3))},
        "actions": jnp.zeros((b, 2)),
        "rewards": jnp.zeros(b),
        "terminated": jnp.zeros(b, bool),
        "truncated": jnp.zeros(b, bool),
        "intervened": jnp.zeros(b, bool),
        "next_observations": {"state": jnp.ones((b, 3))},
    }
    buffer = replay.init(step, 40)
    for t in range(6):
        ended = jnp.array([t == 4, t == 4])  # both worlds end at t = 4 (truncated) ...
        s = {**step, "truncated": ended}
        # ... world 0 because it diverged, world 1 at its time limit
        buffer = replay.insert(buffer, s, next_valid=jnp.array([t != 4, True]))
    # chunks starting at t = 2 end at t = 4; ages count back from the newest row (t = 5)
    batch = replay.gather_chunks(buffer, jnp.array([3, 3]), jnp.array([0, 1]), horizon, 0.9)
    np.testing.assert_array_equal(batch["valid"], [[1, 1, 1], [1, 1, 1]])
    np.testing.assert_array_equal(batch["next_valid"], [0.0, 1.0])
    np.testing.assert_array_equal(batch["bootstrap"], [0.0, 1.0])


def test_offline_half_draws_takeovers_in_proportion():
    """sample_mixed's offline half is uniform over demos + intervened online slots, and its
    takeover rows are exactly the intervened ones."""
    demo = make_history(4, 30, seed=1)
    demo["intervened"][:] = False
    online_hist = make_history(4, 30, seed=2)
    online_hist["intervened"][:] = False
    online_hist["intervened"][5:15, 2] = True  # 10 takeover steps of world 2
    online_hist["observations"]["state"][..., 2] += 1000.0  # mark online observations
    offline, online = fill(demo, 120), fill(online_hist, 120)
    sample = jax.jit(replay.sample_mixed, static_argnums=(3, 4, 5, 6))
    batch = sample(offline, online, jax.random.key(0), 4096, 3, 0.9, True)
    half = batch["observations"]["state"][:2048]
    from_online = np.asarray(half[:, 2] >= 1000.0)
    # 10 takeovers among 120 demo transitions
    assert abs(from_online.mean() - 10 / 130) < 0.02
    np.testing.assert_array_equal(np.asarray(half[from_online, 1]), 2.0)  # world 2 ...
    t = np.asarray(half[from_online, 0])
    assert ((t >= 5) & (t < 15)).all()  # ... at its takeover steps
    np.testing.assert_array_equal(np.asarray(batch["intervened"][:2048][from_online, 0]), 1.0)
    plain = sample(offline, online, jax.random.key(0), 4096, 3, 0.9, False)
    assert (np.asarray(plain["observations"]["state"][:2048, 2]) < 1000.0).all()
    # the default is the paper's routing: takeovers reach batches through the online half only
    default = jax.jit(replay.sample_mixed, static_argnums=(3, 4, 5))
    batch = default(offline, online, jax.random.key(0), 4096, 3, 0.9)
    assert (np.asarray(batch["observations"]["state"][:2048, 2]) < 1000.0).all()
    assert (np.asarray(batch["observations"]["state"][2048:, 2]) >= 1000.0).all()
    # no takeovers yet: the offline half is all demos, and nothing invalid leaks in
    none = fill(make_history(4, 30, seed=3), 120)
    none = none.replace(data={**none.data, "intervened": jnp.zeros_like(none.data["intervened"])})
    batch = sample(offline, none, jax.random.key(1), 512, 3, 0.9, True)
    assert (np.asarray(batch["valid"][:256, 0]) == 1).all()


@pytest.mark.parametrize(("num_envs", "num_episodes"), [(3, 3), (3, 7), (4, 2)])
def test_from_episodes_keeps_the_first_episodes_round_robin(num_envs, num_episodes):
    """Against a Python loop: env e's k-th episode is kept iff k * B + e < num_episodes; the
    kept steps lie in one column, env by env, in time order; chunks never leave them."""
    history = make_history(num_envs, 40, seed=num_envs + num_episodes, p_term=0.12)
    done = history["terminated"] | history["truncated"]
    want = []  # (t, env) of every kept step, in the order the buffer must hold them
    for e in range(num_envs):
        k = 0
        for t in range(done.shape[0]):
            if k * num_envs + e < num_episodes:
                want.append((t, e))
            k += int(done[t, e])
    buffer, keep = jax.jit(replay.from_episodes, static_argnums=1)(
        jax.tree.map(jnp.asarray, history), num_episodes
    )
    assert int(buffer.size) == len(want) == int(np.sum(keep)) and buffer.num_envs == 1
    ts, es = (np.array(v) for v in zip(*want, strict=True))
    state = np.asarray(buffer.data["observations"]["state"][: len(want), 0])
    np.testing.assert_array_equal(state[:, 0], ts)  # time
    np.testing.assert_array_equal(state[:, 1], es)  # env
    kept_ends = np.asarray(buffer.data["terminated"][:, 0] | buffer.data["truncated"][:, 0])
    assert kept_ends[: len(want)].sum() == min(num_episodes, int(done.sum()))
    assert not kept_ends[len(want) :].any()  # the rest writes no final frames
    # every sampled chunk starts at a kept step and reads only kept steps as valid
    batch = replay.sample_chunks(buffer, jax.random.key(0), 256, 4, 0.9)
    starts = np.asarray(batch["observations"]["state"])
    assert {(int(a), int(b)) for a, b in starts[:, :2]} <= set(want)
    # a bootstrapped target reads a kept step or the final frame (time + 0.5) of a kept end
    boot = np.asarray(batch["bootstrap"]) > 0
    nxt = np.asarray(batch["next_observations"]["state"])[boot]
    assert boot.any()
    kept = set(want)
    for t, e in nxt[:, :2]:
        if t % 1 == 0.5:  # a final frame: of a kept episode's end
            assert (int(t), int(e)) in kept and done[int(t), int(e)]
        else:
            assert (int(t), int(e)) in kept
    # never across the seam between two kept episodes: same world, same episode as the start
    np.testing.assert_array_equal(nxt[:, 1:], starts[boot][:, 1:])


def test_from_episodes_never_bootstraps_from_a_diverged_demo_end():
    """Stage I passes ``next_valid = ~diverged``: a kept episode that ended by diverging writes
    no final frame, so every chunk reaching that end has next_valid = 0."""
    history = make_history(2, 40, seed=5, p_term=0.0, p_trunc=0.1)
    done = history["truncated"]
    t_end = int(np.argmax(done[:, 0]))  # env 0's first episode diverged at its last step
    next_valid = np.ones_like(done)
    next_valid[t_end, 0] = False
    buffer, _ = replay.from_episodes(jax.tree.map(jnp.asarray, history), 4, next_valid)
    h = 3
    batch = replay.sample_chunks(buffer, jax.random.key(0), 2048, h, 0.9)
    start = np.asarray(batch["observations"]["state"])
    reaches = (start[:, 1] == 0) & (start[:, 2] == 0) & (start[:, 0] > t_end - h)
    assert reaches.any() and (np.asarray(batch["next_valid"])[reaches] == 0).all()
    boot = np.asarray(batch["bootstrap"]) > 0
    nxt = np.asarray(batch["next_observations"]["state"])[boot]
    assert boot.any() and not ((nxt[:, 0] == t_end + 0.5) & (nxt[:, 1] == 0)).any()
    # the same episodes without the mark bootstrap from that end's final frame
    plain, _ = replay.from_episodes(jax.tree.map(jnp.asarray, history), 4)
    batch = replay.sample_chunks(plain, jax.random.key(0), 2048, h, 0.9)
    assert (np.asarray(batch["next_valid"])[reaches] == 1).all()
