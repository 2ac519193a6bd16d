"""Orbax checkpoints: exact round trips, and clear errors for missing, partial, corrupt or
mismatched checkpoints (no environment involved: these run in seconds)."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from flax import struct
from mujoco import mjx

from iil_jax import checkpoint as ckpt


def _state(width=3):
    return {
        "params": {"w": jnp.arange(2 * width, dtype=jnp.float32).reshape(2, width)},
        "key": jax.random.key(7),
        "keys": jax.random.split(jax.random.key(1), 4),
        "empty": jnp.zeros((0, 5)),  # e.g. an MJX contact array of a contact-free model
        "step": jnp.int32(3),
    }


def _save(root, state, epoch=1, meta=None):
    mngr = ckpt.manager(root)
    ckpt.save(mngr, epoch, state["params"], state, meta or {"config": {"a": 1}, "seeds": [0]})
    return mngr


def _abstract(state):
    return jax.eval_shape(lambda: state["params"]), jax.eval_shape(lambda: state)


def test_round_trip_is_exact_including_keys_and_empty_arrays(tmp_path):
    state = _state()
    _save(tmp_path / "checkpoints", state)
    agent, restored, meta = ckpt.restore(tmp_path, *_abstract(state))
    assert meta["epoch"] == 1 and meta["config"] == {"a": 1}
    np.testing.assert_array_equal(agent["w"], state["params"]["w"])
    for a, b in zip(
        jax.tree.leaves(ckpt.to_raw(restored)), jax.tree.leaves(ckpt.to_raw(state)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert restored["empty"].shape == (0, 5)
    # restored keys draw what the originals draw
    np.testing.assert_array_equal(
        jax.random.uniform(restored["key"], (3,)), jax.random.uniform(state["key"], (3,))
    )


def test_latest_checkpoint_is_restored(tmp_path):
    mngr = ckpt.manager(tmp_path / "checkpoints")
    for epoch in (0, 5, 10):
        s = _state()
        s["step"] = jnp.int32(epoch)
        ckpt.save(mngr, epoch, s["params"], s, {"seeds": [0]})
    _, restored, meta = ckpt.restore(tmp_path, *_abstract(_state()))
    assert meta["epoch"] == 10 and int(restored["step"]) == 10


def test_missing_checkpoint_says_so(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no checkpoints found"):
        ckpt.read_meta(tmp_path)
    (tmp_path / "checkpoints").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="no finished checkpoint"):
        ckpt.read_meta(tmp_path)


def test_mismatched_shapes_are_named(tmp_path):
    _save(tmp_path / "checkpoints", _state(width=3))
    with pytest.raises(ckpt.CheckpointError, match=r"w.*shape \(2, 3\).*\(2, 4\)"):
        ckpt.restore(tmp_path, *_abstract(_state(width=4)))


def test_partial_and_corrupt_checkpoints_fail_clearly(tmp_path):
    state = _state()
    root = tmp_path / "checkpoints"
    _save(root, state)
    shutil.rmtree(root / "1" / "state")  # an item lost
    with pytest.raises(ckpt.CheckpointError, match="state"):
        ckpt.restore(tmp_path, *_abstract(state))
    shutil.rmtree(root)
    _save(root, state)
    for f in (root / "1" / "agent").rglob("*"):  # the array data overwritten with garbage
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(ckpt.CheckpointError):
        ckpt.restore(tmp_path, *_abstract(state))


def test_other_format_versions_are_refused(tmp_path):
    mngr = ckpt.manager(tmp_path / "checkpoints")
    import orbax.checkpoint as ocp

    s = _state()
    mngr.save(
        0,
        args=ocp.args.Composite(
            agent=ocp.args.StandardSave(ckpt.to_raw(s["params"])),
            state=ocp.args.StandardSave(ckpt.to_raw(s)),
            meta=ocp.args.JsonSave({"format_version": 99}),
        ),
    )
    mngr.wait_until_finished()
    with pytest.raises(ckpt.CheckpointError, match="format 99"):
        ckpt.read_meta(tmp_path)


def test_a_step_directory_names_its_step(tmp_path):
    mngr = ckpt.manager(tmp_path / "checkpoints")
    for epoch in (0, 5):
        s = _state()
        s["step"] = jnp.int32(epoch)
        ckpt.save(mngr, epoch, s["params"], s, {"seeds": [0]})
    _, restored, meta = ckpt.restore(tmp_path / "checkpoints" / "0", *_abstract(_state()))
    assert meta["epoch"] == 0 and int(restored["step"]) == 0
    assert ckpt.read_meta(tmp_path / "checkpoints" / "5")["epoch"] == 5
    assert ckpt.read_meta(tmp_path)["epoch"] == 5


@struct.dataclass
class _AnswersShape:
    """A pytree node with a `shape` attribute that is no array (as MJX's Data under Warp)."""

    x: jax.Array

    @property
    def shape(self):
        return "not an array"


def _assert_round_trip(tmp_path, state):
    _save(tmp_path / "checkpoints", state)
    _, restored, _ = ckpt.restore(tmp_path, *_abstract(state))
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for a, b in zip(
        jax.tree.leaves(ckpt.to_raw(restored)), jax.tree.leaves(ckpt.to_raw(state)), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_a_node_with_a_shape_attribute_is_not_taken_for_a_leaf(tmp_path):
    state = {**_state(), "node": _AnswersShape(x=jnp.arange(4.0))}
    _assert_round_trip(tmp_path, state)


@pytest.mark.parametrize("impl", ["jax", "warp"])
def test_mjx_data_of_each_impl_round_trips(tmp_path, impl):
    if impl == "warp":
        pytest.importorskip("warp")  # the warp extra; Data is built on CPU, never stepped
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 .1"/>'
        '<body pos="0 0 .2"><freejoint/><geom size=".1"/></body></worldbody></mujoco>'
    )
    data = mjx.make_data(m, impl=impl)
    data = data.replace(qpos=data.qpos + 0.5)
    _assert_round_trip(tmp_path, {**_state(), "data": data})
