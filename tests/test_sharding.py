"""One run over several devices (`iil_jax/sharding.py`). The suite's process has 4 CPU devices
(conftest.py), so the sharded paths run here as they would on 4 GPUs of one host: where each
part of the state lives, the same protocol on 1, 2 and 4 devices, and a checkpoint written on 4
devices resumed on 2."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax import checkpoint, sharding, train
from iil_jax import config as config_lib
from iil_jax.training import loop
from tests.test_train import compiled_programs

TINY = [
    "train.num_demos=2",
    "train.buffer_capacity=400",
    "train.eval_episodes=4",
    "env.num_envs=4",
    "env.horizon=40",
    "agent.actor_hidden_dims=[32,32]",
    "agent.critic_hidden_dims=[32,32]",
    "agent.batch_size=16",
    "train.steps_per_epoch=4",  # the epochs `_protocol_run` calls
]
COUNTS = (1, 2, 4)
# conftest.py gives the process 4 CPU devices unless XLA_FLAGS already names a device count
pytestmark = pytest.mark.skipif(jax.device_count() < 4, reason="needs 4 devices (conftest.py)")


def _cfg(devices: int, *extra: str) -> config_lib.Config:
    return config_lib.load_config(None, [*TINY, f"mesh.devices={devices}", *extra])


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["env.num_envs=6"], "env.num_envs"),
        (["agent.batch_size=18"], "agent.batch_size"),
        (["mesh.devices=-1"], "mesh.devices"),
    ],
)
def test_uneven_splits_are_rejected_naming_the_key(overrides, key):
    with pytest.raises(config_lib.ConfigError, match=key.replace(".", r"\.")):
        config_lib.load_config(None, [*TINY, "mesh.devices=4", *overrides])


def test_more_devices_than_there_are_and_uneven_seeds_are_rejected():
    with pytest.raises(config_lib.ConfigError, match=r"mesh\.devices=8: this process sees 4"):
        loop.compile_phases(_cfg(8, "env.num_envs=8"))
    with pytest.raises(config_lib.ConfigError, match="--seeds"):
        loop.compile_phases(_cfg(4), 3)


def test_a_resume_may_move_a_run_to_other_devices_and_nothing_else(tmp_path, capsys):
    assert train.main(["--resume", str(tmp_path), "--set", "env.num_envs=2"]) == 2
    assert "every --set but mesh.*" in capsys.readouterr().err


def _protocol_run(devices: int, *extra: str) -> tuple[loop.Phases, object, dict]:
    """Stage I's data, a warm-up and an online epoch of 4 steps with the agent as created,
    then 5 BC steps and an online update."""
    ph = loop.compile_phases(_cfg(devices, *extra))
    # compiled ahead for the layouts the specs give, as a run does (`train.compile_workers`)
    lowered = dict(ph.lower(loop.seed_keys((0,))))
    loop.precompile([(k, lowered[k]) for k in ("demos", "init", "collect")], workers=2)
    with compiled_programs() as compiled:
        state, stats = ph.init(loop.seed_keys((0,)))
        records = []
        for share in (False, True):
            state, rec = ph.collect(state, 4, jnp.asarray(share), jnp.asarray(4, jnp.int32))
            records.append(rec)
        state, bc = ph.update(state, 5, "bc")
        state, online = ph.update(state, 1, "online")
    outputs = {"demos": stats, "records": records, "bc": bc, "online": online}
    return ph, state, jax.device_get(outputs), compiled


def _worst(ref, out) -> tuple[float, str]:
    """The largest difference |a - b| / max(|a|, 1) (relative, absolute below 1) over two
    like trees, and where."""
    rows = []
    for (path, a), b in zip(
        jax.tree_util.tree_flatten_with_path(ref)[0], jax.tree.leaves(out), strict=True
    ):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if a.size:
            diff = np.abs(a - b) / np.maximum(np.abs(a), 1.0)
            rows.append((float(np.max(diff)), jax.tree_util.keystr(path)))
    return max(rows)


class _Runs(dict):
    """`_protocol_run(n)` for each device count, made at its first use (a test of one count
    compiles no other)."""

    def __missing__(self, devices: int):
        self[devices] = _protocol_run(devices)
        return self[devices]


@pytest.fixture(scope="module")
def runs():
    return _Runs()


@pytest.mark.slow  # one more compilation of the protocol (~6 min on 2 cores)
def test_a_mesh_of_one_device_runs_the_sharded_programs_to_the_same_result(runs):
    """`mesh.force` puts one device's run through the sharded programs (what bench_scale.py
    --mesh-on-one times against the unsharded ones): the state is laid out on the mesh, and
    the protocol's outputs are those of the unsharded run."""
    ph, state, out, compiled = _protocol_run(1, "mesh.force=true")
    assert ph.mesh is not None and ph.mesh.size == 1
    # on one device XLA reports a split as replicated (the same layout); the arrays are the mesh's
    for leaf in jax.tree.leaves(state):
        assert isinstance(leaf.sharding, jax.sharding.NamedSharding)
        assert leaf.sharding.mesh == ph.mesh
    assert "init_placed" not in compiled and "collect_placed" not in compiled, compiled
    ref = runs[1][2]
    assert ref["demos"] == out["demos"]
    for part in ("records", "bc", "online"):
        diff, where = _worst(ref[part], out[part])
        assert diff <= 1e-5, f"{part}{where} differs by {diff:.3g} on a 1-device mesh"


def _spec(x) -> jax.sharding.PartitionSpec:
    s = x.sharding
    return s.spec if isinstance(s, jax.sharding.NamedSharding) else sharding.REPLICATED


@pytest.mark.slow  # the fixture compiles the protocol per device count (~6 min each, 2 cores)
@pytest.mark.parametrize("devices", (2, 4))
def test_each_part_of_the_state_lives_where_the_mesh_puts_it(runs, devices):
    ph, state, _, _ = runs[devices]
    assert ph.mesh.size == devices
    world, column = sharding.split(0), sharding.split(1)
    for leaf in jax.tree.leaves(state.collector):
        if not leaf.size:  # an empty field (a tendon-free model's): nothing to place
            continue
        assert _spec(leaf) == world and len(leaf.sharding.device_set) == devices
        # each device holds its own worlds' share
        assert {s.data.shape[0] for s in leaf.addressable_shards} == {leaf.shape[0] // devices}
    online = state.online
    for leaf in jax.tree.leaves((online.data, online.final_obs, online.final_index)):
        assert _spec(leaf) == column
    assert _spec(online.final_ptr) == world and _spec(online.ptr) == sharding.REPLICATED
    for leaf in jax.tree.leaves((state.agent, state.offline, state.epoch)):
        assert _spec(leaf) == sharding.REPLICATED


@pytest.mark.slow
@pytest.mark.parametrize("devices", (2, 4))
def test_one_two_and_four_devices_run_the_same_protocol(runs, devices):
    """Per-world work is the same program on every device and the random draws are
    partitionable, so Stage I and collection with a given agent agree to float rounding of the
    physics. A learner batch is reduced over devices in another order; Adam turns the rounding
    of near-zero gradients into steps of the learning rate's size, so the updates agree to
    about 1e-4 (measured: 4e-5 after 5 BC steps on 4 devices; 4e-3 after 3 online updates)."""
    ref, out = runs[1][2], runs[devices][2]
    assert ref["demos"] == out["demos"]
    for part, tol in (("records", 1e-5), ("bc", 1e-3), ("online", 1e-3)):
        diff, where = _worst(ref[part], out[part])
        assert diff <= tol, f"{part}{where} differs by {diff:.3g} on {devices} devices"


@pytest.mark.slow
@pytest.mark.parametrize("devices", COUNTS)
def test_programs_compiled_ahead_take_the_state_as_it_lies(runs, devices):
    """Stage I and the collection epochs, compiled ahead for the layouts the specs give, are
    the programs the calls run: every program leaves the state where the specs put it, empty
    fields included (replicated: a program returns an empty array so whatever it was asked;
    when the specs split them, the first epoch on a mesh compiled again)."""
    compiled = runs[devices][3]
    assert "init_placed" not in compiled and "collect_placed" not in compiled, compiled


@pytest.mark.slow
def test_a_checkpoint_written_on_four_devices_resumes_on_two(runs, tmp_path):
    _, state4, _, _ = runs[4]
    ph2 = runs[2][0]
    mngr = checkpoint.manager(tmp_path / checkpoint.CHECKPOINT_DIR)
    checkpoint.save(mngr, 2, state4, {"seeds": [0]})
    abstract = loop.abstract_state(_cfg(2))
    restored, meta = checkpoint.restore(tmp_path, abstract, shardings=ph2.state_shardings(abstract))
    assert meta["epoch"] == 2
    for a, b in zip(
        jax.tree.leaves(checkpoint.to_raw(restored)),
        jax.tree.leaves(checkpoint.to_raw(state4)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    leaf = jax.tree.leaves(restored.collector.queue)[0]
    assert len(leaf.sharding.device_set) == 2 and _spec(leaf) == sharding.split(0)
    # and it trains on: the 2-device programs take the restored state as it lies
    restored, rec = ph2.collect(restored, 4, jnp.asarray(True), jnp.asarray(4, jnp.int32))
    restored, info = ph2.update(restored, 3, "online")
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves((rec, info)))


@pytest.mark.slow  # a vmapped sweep's programs: ~8 min on 2 cores
def test_a_sweep_splits_its_seeds_whole_over_the_devices():
    ph = loop.compile_phases(_cfg(2), 2)
    state, stats = ph.init(loop.seed_keys((0, 1)))
    state, _ = ph.collect(state, 4, jnp.asarray(False), jnp.asarray(4, jnp.int32))
    state, info = ph.update(state, 1, "online")
    seeds = jax.sharding.NamedSharding(ph.mesh, sharding.split(0))
    for leaf in jax.tree.leaves(state):
        if not leaf.size:
            continue
        assert leaf.sharding.is_equivalent_to(seeds, leaf.ndim)
        # one seed per device: its worlds and buffers whole
        assert {s.data.shape[0] for s in leaf.addressable_shards} == {1}
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves((stats, info)))
