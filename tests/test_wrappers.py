"""Batched worlds with auto-reset: finiteness over a long random rollout, resets, randomisation."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.envs import ACTION_DIM, BatchEnv, EnvConfig, InitialCondition, WindowInsertionEnv
from iil_jax.envs.mjx_data import shared_leaves
from iil_jax.envs.wrappers import SeedFoldedEnv, resolve_batch_mode


@pytest.fixture(scope="module")
def jit_batch(env, batch_env):
    """One compiled batched reset (random starts are sampled outside it) and one batched step:
    each compiles an MJX program for tens of seconds on CPU, so every test here shares them."""
    sample = jax.jit(jax.vmap(env.sample_initial_condition))
    reset = jax.jit(chex.assert_max_traces(batch_env.reset, n=1))
    step = jax.jit(chex.assert_max_traces(batch_env.step, n=1))

    def random_reset(key):
        key_init, key_reset = jax.random.split(key)
        return reset(key_reset, sample(jax.random.split(key_init, batch_env.num_envs)))

    return random_reset, reset, step


def test_batch_mode_defaults_to_map_on_cpu():
    assert resolve_batch_mode("auto") == ("map" if jax.default_backend() == "cpu" else "vmap")
    assert resolve_batch_mode("vmap") == "vmap"


def test_a_worlds_step_and_reset_are_traced_once_for_every_program_that_calls_them(monkeypatch):
    """A run's programs (demonstrations, collection, evaluation) all step and reset worlds, in
    batches of their own sizes, mapped or vmapped. Tracing MJX is slow Python work (a run's
    tracing took 68 s on 2 cores before, 19 s after), so one world's step and reset are traced
    once for all of them."""
    traces = {"_step": 0, "_reset": 0}
    for name in traces:
        original = getattr(WindowInsertionEnv, name)

        def counted(self, *args, _original=original, _name=name, **kwargs):
            traces[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(WindowInsertionEnv, name, counted)
    key = jax.random.key(0)
    for mode in ("map", "vmap"):
        env = WindowInsertionEnv(EnvConfig(batch_mode=mode))
        traces.update(_step=0, _reset=0)
        # e.g. the training worlds' collection (auto-reset) and a smaller evaluation (no reset)
        for n, step in ((2, "step"), (3, "step_worlds")):
            batch = BatchEnv(env, n)
            state = jax.eval_shape(batch.reset, key)
            jax.jit(getattr(batch, step)).lower(state, jnp.zeros((n, ACTION_DIM)))
        assert traces == {"_step": 1, "_reset": 1}, mode


def test_randomisation_varies_per_world(batch_env, jit_batch):
    reset, _, _ = jit_batch
    state = reset(jax.random.key(1))
    fr = np.asarray(state.info["friction"])
    assert fr.shape == (2, 5) and np.all((fr >= 0.4) & (fr <= 0.8))
    assert np.abs(fr[0] - fr[1]).min() > 0  # every surface differs between the two worlds
    assert len(np.unique(fr)) == fr.size
    init = state.info["init"]
    assert np.all(np.abs(np.asarray(init.pos_offset)) <= 0.005)
    assert np.all(np.abs(np.asarray(init.rot_offset_deg)) <= 5.0)
    assert not np.allclose(init.pos_offset[0], init.pos_offset[1])
    qpos = np.asarray(state.data.qpos)
    assert not np.allclose(qpos[0], qpos[1])  # the arm really starts elsewhere (IK per world)


@pytest.mark.slow  # ~1 min on 2 CPU cores
def test_long_random_rollout_stays_finite_and_resets(batch_env, jit_batch):
    """600 control steps (a full horizon) of random actions over two worlds."""
    reset, _, step = jit_batch
    state = reset(jax.random.key(2))
    actions = jax.random.uniform(jax.random.key(3), (600, 2, 7), minval=-1.0, maxval=1.0)
    actions = actions.at[..., 6].set(jnp.where(actions[..., 6] > -0.6, 1.0, -1.0))
    out = []
    for a in actions:  # a test may loop in Python: the compiled step is what is under test
        state = step(state, a)
        # typed keys are not numpy
        info = {k: v for k, v in state.info.items() if k not in ("rng", "obs_rng")}
        out.append(jax.tree.map(np.asarray, (state.obs, state.reward, state.done, info)))
    obs, reward, done, info = jax.tree.map(lambda *x: np.stack(x), *out)
    chex.assert_tree_all_finite((obs, reward, info["terminal_obs"], state.data.qpos))
    assert done.sum() >= 1  # drops, timeouts: worlds did finish and restart
    np.testing.assert_array_equal(done, info["terminated"] + info["truncated"])
    assert np.all(np.asarray(state.info["step"]) < 600)
    np.testing.assert_array_equal(reward, info["success"])


def test_auto_reset_after_success_keeps_terminal_obs(batch_env, jit_batch):
    _, pinned, step = jit_batch
    init = jax.tree.map(lambda x: jnp.stack([x, x]), InitialCondition.make())
    state = pinned(jax.random.key(4), init)
    push = jnp.tile(jnp.array([1.0, 0, 0, 0, 0, 0, 1.0]), (2, 1))
    for _ in range(10):
        state = step(state, push)
        if float(state.done[0]):
            break
    assert float(state.reward[0]) == 1.0 and float(state.info["terminated"][0]) == 1.0
    assert int(state.info["step"][0]) == 0  # the world restarted...
    seated = np.asarray(state.info["terminal_obs"]["state"][0])
    restarted = np.asarray(state.obs["state"][0])
    assert abs(seated[18]) < 0.2 and restarted[18] < -5  # ...and the axial error (cm) shows it


def test_diverged_world_is_reset_and_counted(batch_env, jit_batch):
    reset, _, step = jit_batch
    state = reset(jax.random.key(5))
    qvel = state.data.qvel.at[0, 3].set(jnp.inf)
    state = state.replace(data=state.data.replace(qvel=qvel))
    out = step(state, jnp.zeros((2, 7)).at[:, 6].set(1.0))
    assert np.asarray(out.metrics["env/diverged"]).tolist() == [1.0, 0.0]
    assert np.asarray(out.info["truncated"]).tolist() == [1.0, 0.0]
    assert int(out.info["step"][0]) == 0 and int(out.info["step"][1]) == 1
    chex.assert_tree_all_finite((out.obs, out.data.qpos, out.data.qvel, out.reward))


def test_sized_batches_get_a_warp_contact_buffer_that_holds_them():
    pytest.importorskip("warp")  # the warp extra; the env is built on CPU, never stepped
    env = WindowInsertionEnv(EnvConfig(impl="warp", num_envs=2))
    with pytest.raises(ValueError, match="num_envs >= 5"):
        BatchEnv(env, 5)  # contacts for 2 worlds would be shared by 5
    big = BatchEnv.sized(env, 5)
    assert big.num_envs == 5 and big.env.cfg.num_envs == 5 and big.env is not env
    assert BatchEnv.sized(env, 2).env is env  # no copy when the buffer suffices
    jax_env = WindowInsertionEnv(EnvConfig(num_envs=2))
    assert BatchEnv.sized(jax_env, 5).env is jax_env  # the JAX impl has no shared buffer


def test_a_folded_warp_state_leaves_the_seed_vmap_with_its_shared_buffers_unbatched():
    """MJX passes Warp's shared contact buffers through vmap as they are: a seed-batched one
    escaped the sweep's vmap as a tracer and failed Stage I on a GPU. They leave it in one
    seed's size, every per-world leaf with the seed axis in front."""
    pytest.importorskip("warp")  # the warp extra; traced on CPU, never stepped
    env = WindowInsertionEnv(EnvConfig(impl="warp", num_envs=2, batch_mode="vmap"))
    folded = SeedFoldedEnv(BatchEnv.sized(env, 2), BatchEnv.sized(env, 6), 3)
    keys = jax.random.split(jax.random.key(0), 3)
    with jax.checking_leaks():
        state = jax.eval_shape(jax.vmap(folded.reset), keys)
    impl = state.data._impl
    assert state.data.qpos.shape[:2] == (3, 2) and state.obs["proprio"].shape[:2] == (3, 2)
    assert impl.contact__dist.shape == (2 * env.cfg.warp_contacts_per_world,)
    assert impl.nacon.shape == (1,)
    shared = shared_leaves(state)
    assert shared.data._impl.contact__dist and not shared.data.qpos
    assert not any(jax.tree.leaves(shared_leaves(state.obs)))


def test_a_warp_sweep_folds_on_a_mesh_of_fewer_devices_than_seeds():
    """4 seeds on 2 devices: the folded batch's Warp contact counter is one per device, and it
    leaves the seed vmap in one seed's shape, as Warp's other shared buffers do (this fold
    raised before). Traced, never stepped."""
    pytest.importorskip("warp")
    from iil_jax.sharding import MeshConfig, make_mesh
    from iil_jax.training import phases

    env = WindowInsertionEnv(EnvConfig(impl="warp", num_envs=2, batch_mode="vmap"))
    batch = phases._split_envs(env, 8, make_mesh(MeshConfig(devices=2)))
    folded = SeedFoldedEnv(BatchEnv.sized(env, 2, exact=True), batch, 4)
    assert jax.eval_shape(batch.reset, jax.random.key(0)).data._impl.nacon.shape == (2,)
    keys = jax.random.split(jax.random.key(0), 4)
    state = jax.eval_shape(jax.vmap(folded.reset), keys)
    assert state.data.qpos.shape[:2] == (4, 2) and state.data._impl.nacon.shape == (1,)
    stepped = jax.eval_shape(jax.vmap(folded.step), state, jnp.zeros((4, 2, ACTION_DIM)))
    assert jax.tree.map(lambda a: a.shape, stepped) == jax.tree.map(lambda a: a.shape, state)


def _folded_rollout(
    impl: str, batch_mode: str, seeds: int = 2, worlds: int = 2, steps: int = 3, devices: int = 0
):
    """(folded, per seed alone): reset + `steps` steps of random actions of `seeds` seeds'
    worlds, once vmapped over seeds through a `SeedFoldedEnv`, once each seed alone; the first
    world's episode ends at the first step, so the fold's auto-reset is exercised. `devices`:
    the folded batch split over a mesh of that many devices, as a sweep's on several GPUs."""
    from iil_jax.sharding import MeshConfig, make_mesh
    from iil_jax.training import phases

    cfg = EnvConfig(impl=impl, num_envs=worlds, batch_mode=batch_mode, horizon=steps + 2)
    env = WindowInsertionEnv(cfg)
    local = BatchEnv.sized(env, worlds, exact=True)
    if devices:
        mesh = make_mesh(MeshConfig(devices=devices))
        batch = phases._split_envs(env, seeds * worlds, mesh)
    else:
        batch = BatchEnv.sized(env, seeds * worlds, exact=True)
    folded = SeedFoldedEnv(local, batch, seeds)
    keys = jax.random.split(jax.random.key(7), seeds)
    actions = jax.random.uniform(jax.random.key(8), (steps, seeds, worlds, 7), minval=-1, maxval=1)
    actions = actions.at[..., 6].set(1.0)  # suction held: no episode ends by a drop

    def roll(batch, key, acts):
        state = batch.reset(key)
        info = {**state.info, "step": state.info["step"].at[0].set(cfg.horizon - 1)}

        def body(s, a):
            s = batch.step(s, a)
            return s, (s.obs, s.reward, s.done, s.data.qpos, s.data.qvel, s.info["step"])

        return jax.lax.scan(body, state.replace(info=info), acts)[1]

    sweep = jax.jit(jax.vmap(chex.assert_max_traces(lambda k, a: roll(folded, k, a), n=1), (0, 1)))
    got = sweep(keys, actions)
    jax.block_until_ready(sweep(keys, actions))  # no retrace
    alone = jax.jit(lambda k, a: roll(local, k, a))
    return got, [alone(keys[s], actions[:, s]) for s in range(seeds)]


def _assert_folded_equal(got, want, atol: float):
    # the seeds start elsewhere, so a mix-up of their worlds could not pass the tolerance
    qpos = [np.asarray(w[3]) for w in want]
    assert np.abs(qpos[0] - qpos[1]).max() > 10 * max(atol, 1e-6)
    for s, ws in enumerate(want):
        mine = jax.tree.map(lambda g, s=s: g[s], got)
        jax.tree.map(lambda g, w: np.testing.assert_allclose(g, w, atol=atol, rtol=0), mine, ws)
    steps = np.asarray(got[-1])  # [S, T, worlds] step counters: the timed-out world restarted
    seeds = len(want)
    assert steps[:, -1, 0].tolist() == [2] * seeds and steps[:, -1, 1].tolist() == [3] * seeds


def test_folded_seeds_step_as_each_seed_alone():
    """Two seeds' worlds folded into one batch (the JAX impl, one world at a time on CPU) take
    the steps each seed takes alone, resets included."""
    _assert_folded_equal(*_folded_rollout("jax", "auto"), atol=0.0)


@pytest.mark.slow  # Warp's kernels compile for the CPU
def test_folded_seeds_under_warp_step_as_each_seed_alone():
    """Under Warp the seeds' worlds are one Warp batch (vmapped, as on a GPU). Warp's solver is
    not bitwise deterministic and a batch of 4 worlds reduces in another order than one of 2:
    joint velocities were seen 1.4e-5 apart after 2 steps, the flange force feature (log-scaled,
    near zero in free motion) 3.7e-4."""
    pytest.importorskip("warp")
    _assert_folded_equal(*_folded_rollout("warp", "vmap"), atol=1e-3)


@pytest.mark.slow  # Warp's kernels compile for the CPU
def test_folded_seeds_under_warp_on_a_mesh_of_fewer_devices_step_as_each_seed_alone():
    """4 seeds on 2 devices: each device steps one Warp batch of its 2 seeds' worlds. Warp's
    contact counter is one per device there, not one per seed; it is handed to that device's
    seeds and taken back from the first of them (folding it raised before)."""
    pytest.importorskip("warp")
    _assert_folded_equal(*_folded_rollout("warp", "vmap", seeds=4, devices=2), atol=1e-3)


@pytest.mark.parametrize("worlds", ("batch_env", "eval_env", "demo_env"))
def test_a_sweeps_envs_fold_at_every_size_the_protocol_steps(worlds):
    """A sweep's held-out and demo batches are smaller than its training batch: each seed's
    Warp contact buffer must be sized for its own worlds, or the fold cannot lay the seeds'
    buffers end to end (a GPU sweep failed so at its first evaluation and in BC's Stage I)."""
    pytest.importorskip("warp")  # traced on CPU, never stepped
    from iil_jax import config as config_lib
    from iil_jax.training import phases

    cfg = config_lib.load_config(
        None,
        ["env.impl=warp", "env.batch_mode=vmap", "env.num_envs=4", "train.eval_episodes=2",
         "train.num_demos=3"],
    )  # fmt: skip
    env = getattr(phases.protocol(cfg, split_worlds=False, num_seeds=2), worlds)
    keys = jax.random.split(jax.random.key(0), 2)
    state = jax.eval_shape(jax.vmap(env.reset), keys)
    assert state.data.qpos.shape[:2] == (2, env.num_envs)
    per_world = cfg.env.warp_contacts_per_world
    assert state.data._impl.contact__dist.shape == (env.num_envs * per_world,)
