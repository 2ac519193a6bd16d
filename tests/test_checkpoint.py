"""Orbax checkpoints: exact round trips, and clear errors for missing, partial, corrupt or
mismatched checkpoints (no environment involved: these run in seconds). Policy directories
(`save_policy` / `load_policy`): the agent alone, restored without the trainer (an env is built
for its observation spec, nothing of MJX compiles)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import struct
from mujoco import mjx

from iil_jax import checkpoint as ckpt
from iil_jax import config as config_lib
from iil_jax.agents import AGENT_CONFIGS, AGENTS
from iil_jax.envs import ACTION_DIM, WindowInsertionEnv


def _state(width=3):
    return {
        "agent": {"w": jnp.arange(2 * width, dtype=jnp.float32).reshape(2, width)},
        "key": jax.random.key(7),
        "keys": jax.random.split(jax.random.key(1), 4),
        "empty": jnp.zeros((0, 5)),  # e.g. an MJX contact array of a contact-free model
        "step": jnp.int32(3),
    }


def _save(root, state, epoch=1, meta=None):
    mngr = ckpt.manager(root)
    ckpt.save(mngr, epoch, state, meta or {"config": {"a": 1}, "seeds": [0]})
    return mngr


def _abstract(state):
    return jax.eval_shape(lambda: state)


def test_round_trip_is_exact_including_keys_and_empty_arrays(tmp_path):
    state = _state()
    _save(tmp_path / "checkpoints", state)
    restored, meta = ckpt.restore(tmp_path, _abstract(state))
    assert meta["epoch"] == 1 and meta["config"] == {"a": 1}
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
        ckpt.save(mngr, epoch, s, {"seeds": [0]})
    restored, meta = ckpt.restore(tmp_path, _abstract(_state()))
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
        ckpt.restore(tmp_path, _abstract(_state(width=4)))


def test_partial_and_corrupt_checkpoints_fail_clearly(tmp_path):
    state = _state()
    root = tmp_path / "checkpoints"
    _save(root, state)
    shutil.rmtree(root / "1" / "state")  # an item lost
    with pytest.raises(ckpt.CheckpointError, match="state"):
        ckpt.restore(tmp_path, _abstract(state))
    shutil.rmtree(root)
    _save(root, state)
    for f in (root / "1" / "state").rglob("*"):  # the array data overwritten with garbage
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(ckpt.CheckpointError):
        ckpt.restore(tmp_path, _abstract(state))


@pytest.mark.parametrize("version", [1, 2, 99])  # 1: agent and state as two items
def test_other_format_versions_are_refused(tmp_path, version):
    mngr = ckpt.manager(tmp_path / "checkpoints")
    mngr.save(
        0,
        args=ocp.args.Composite(
            state=ocp.args.PyTreeSave(ckpt.to_raw(_state())),
            meta=ocp.args.JsonSave({"format_version": version}),
        ),
    )
    mngr.wait_until_finished()
    with pytest.raises(ckpt.CheckpointError, match=f"format {version}.*reads format 3"):
        ckpt.read_meta(tmp_path)
    if version not in ckpt.AGENT_FORMATS:
        with pytest.raises(ckpt.CheckpointError, match=f"format {version}"):
            ckpt.read_meta(tmp_path, agent_only=True)


def test_a_step_directory_names_its_step(tmp_path):
    mngr = ckpt.manager(tmp_path / "checkpoints")
    for epoch in (0, 5):
        s = _state()
        s["step"] = jnp.int32(epoch)
        ckpt.save(mngr, epoch, s, {"seeds": [0]})
    restored, meta = ckpt.restore(tmp_path / "checkpoints" / "0", _abstract(_state()))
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
    restored, _ = ckpt.restore(tmp_path, _abstract(state))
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


# ---------------------------------------------------------------------------------- policies
SMALL = ["agent.actor_hidden_dims=[32,32]", "agent.critic_hidden_dims=[32,32]", "agent.horizon=4"]


@pytest.fixture(scope="module")
def policy():
    """(config, a freshly created QC-FQL agent of it): one seed, as `create` makes it."""
    cfg = config_lib.load_config(None, SMALL)
    spec = WindowInsertionEnv(cfg.env).observation_spec()
    example = {k: jnp.zeros((1, *shape), dtype) for k, (shape, dtype) in spec.items()}
    cls = AGENTS[cfg.method["agent"]]
    agent = jax.jit(lambda key: cls.create(key, example, ACTION_DIM, cfg.agent))(jax.random.key(3))
    return cfg, agent, example


@jax.jit
def _act(agent, obs, key):
    return agent.sample_actions(obs, key)


def test_policy_round_trip_acts_as_the_saved_agent(policy, tmp_path, monkeypatch):
    cfg, agent, example = policy
    d = ckpt.save_policy(tmp_path / "policy", cfg, agent, {"run": "r", "epoch": 7, "seed": 3})
    assert sorted(p.name for p in d.iterdir()) == [ckpt.POLICY_AGENT, ckpt.POLICY_META]
    meta = json.loads((d / ckpt.POLICY_META).read_text())
    assert meta["format"] == ckpt.POLICY_FORMAT and meta["method"] == "qc_fql"
    assert meta["epoch"] == 7 and meta["config"] == config_lib.to_dict(cfg)
    restored_cfg, restored = ckpt.load_policy(d)
    assert restored_cfg == cfg and type(restored) is type(agent)
    # the student's parameters come back exactly; the learner's parts were not kept (NaN)
    np.testing.assert_equal(
        jax.device_get(restored.params["actor"]), jax.device_get(agent.params["actor"])
    )
    for part in (restored.params["critic"], restored.params["flow"], restored.target_critic):
        assert all(np.isnan(x).all() for x in jax.tree.leaves(part))
    obs = jax.tree.map(lambda x: jnp.linspace(-1, 1, x.size).reshape(x.shape), example)
    key = jax.random.key(11)
    np.testing.assert_array_equal(_act(restored, obs, key), _act(agent, obs, key))
    # an export directory holds it as jax/; saving again replaces it
    export_dir = tmp_path / "export"
    ckpt.save_policy(export_dir / ckpt.EXPORT_JAX_DIR, cfg, agent)
    ckpt.save_policy(export_dir / ckpt.EXPORT_JAX_DIR, cfg, agent)
    assert ckpt.policy_dir(export_dir) == export_dir / ckpt.EXPORT_JAX_DIR
    assert ckpt.load_policy(export_dir)[0] == cfg
    assert not list(tmp_path.glob("**/*.partial"))
    monkeypatch.chdir(tmp_path)  # a relative path loads too (Orbax needs an absolute one)
    assert ckpt.load_policy("export")[0] == cfg


@pytest.mark.parametrize(
    "overrides, kept",
    [
        (["train.method=hil_serl", "agent.hidden_dims=[32,32]"], "params.actor."),
        (["train.method=bc", "agent.policy.actor_hidden_dims=[32,32]"], "policy.params.flow."),
        (
            ["train.method=bc", "agent.policy.actor_hidden_dims=[32,32]", "agent.act_with=student"],
            "policy.params.actor.",
        ),
        (  # one encoder for the three networks: the student needs it to act
            [
                "env.obs_mode=pixels",
                "agent.encoder.shared=true",
                "agent.encoder.stem_width=4",
                "agent.encoder.stage_widths=[4]",
                "agent.encoder.norm_groups=2",
                "agent.actor_hidden_dims=[16]",
                "agent.critic_hidden_dims=[16]",
            ],
            ("params.actor.", "params.encoder."),
        ),
    ],
)
def test_every_agent_kind_keeps_what_it_acts_with(overrides, kept, tmp_path):
    cfg = config_lib.load_config(None, overrides)
    spec = WindowInsertionEnv(cfg.env).observation_spec()
    example = {k: jnp.zeros((1, *shape), dtype) for k, (shape, dtype) in spec.items()}
    cls = AGENTS[cfg.method["agent"]]
    agent = jax.jit(lambda key: cls.create(key, example, ACTION_DIM, cfg.agent))(jax.random.key(3))
    d = ckpt.save_policy(tmp_path / "p", cfg, agent)
    saved = ocp.StandardCheckpointer().metadata(d / ckpt.POLICY_AGENT)
    names = list(getattr(getattr(saved, "item_metadata", saved), "tree", saved))
    assert names and all(n.startswith(kept) for n in names), names
    if isinstance(kept, tuple):  # every part kept is there
        assert all(any(n.startswith(k) for n in names) for k in kept), names
    _, loaded = ckpt.load_policy(d)
    obs = jax.tree.map(lambda x: jnp.linspace(-1, 1, x.size).reshape(x.shape), example)
    key = jax.random.key(5)
    np.testing.assert_array_equal(_act(loaded, obs, key), _act(agent, obs, key))


def test_a_format_2_run_still_gives_its_agent_but_does_not_resume(policy, tmp_path):
    """Format 2 differs from 3 in the replay buffers' field names only: its agent restores for
    evaluation and export, while a resume is refused with a message that says so."""
    cfg, agent, example = policy
    state = {"agent": agent, "buffer": {"obs": jnp.zeros((4, 3))}, "epoch": jnp.int32(2)}
    meta = {"config": config_lib.to_dict(cfg), "seeds": [0], "format_version": 2}
    _save(tmp_path / "checkpoints", state, epoch=2, meta=meta)
    with pytest.raises(ckpt.CheckpointError, match=r"format 2.*agent still loads.*resumes"):
        ckpt.restore(tmp_path, _abstract({**state, "buffer": {"observations": jnp.zeros((4, 3))}}))
    restored_cfg, restored = ckpt.restore_agent(tmp_path)
    assert restored_cfg == cfg
    obs = jax.tree.map(lambda x: jnp.linspace(-1, 1, x.size).reshape(x.shape), example)
    key = jax.random.key(2)
    np.testing.assert_array_equal(_act(restored, obs, key), _act(agent, obs, key))


def test_policy_save_refuses_a_sweep_and_foreign_directories(policy, tmp_path):
    cfg, agent, _ = policy
    sweep = jax.tree.map(lambda x: jnp.stack([x, x]), agent)
    with pytest.raises(ckpt.CheckpointError, match="sweep of 2 seeds"):
        ckpt.save_policy(tmp_path / "p", cfg, sweep)
    other = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, alpha=1.0))
    with pytest.raises(ckpt.CheckpointError, match=r"differs from cfg\.agent"):
        ckpt.save_policy(tmp_path / "p", other, agent)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(ckpt.CheckpointError, match="not a policy directory"):
        ckpt.save_policy(tmp_path / "notes", cfg, agent)
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"


def test_policy_load_names_the_missing_corrupt_or_mismatched_file(policy, tmp_path):
    cfg, agent, _ = policy
    d = tmp_path / "policy"
    meta_file, agent_dir = d / ckpt.POLICY_META, d / ckpt.POLICY_AGENT

    def refused(match: str | None, named) -> None:
        with pytest.raises(ckpt.CheckpointError, match=match) as e:
            ckpt.load_policy(d)
        assert str(named) in str(e.value), str(e.value)

    refused("missing", d / ckpt.POLICY_META)  # nothing there
    ckpt.save_policy(d, cfg, agent)
    shutil.rmtree(agent_dir)
    refused("missing", agent_dir)
    ckpt.save_policy(d, cfg, agent)
    meta_file.write_text("{not json")
    refused("unreadable", meta_file)
    ckpt.save_policy(d, cfg, agent)
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**meta, "format": "iil_jax.policy/99"}))
    refused("policy format", meta_file)
    # written by another config: the saved networks are narrower than the config says
    wide = {**meta, "config": {**meta["config"], "agent": {**meta["config"]["agent"]}}}
    wide["config"]["agent"]["actor_hidden_dims"] = [64, 64]
    meta_file.write_text(json.dumps(wide))
    refused("this config builds", agent_dir)
    bad = {**meta, "config": {**meta["config"], "env": {"num_envs": "many"}}}
    meta_file.write_text(json.dumps(bad))
    refused("not valid", meta_file)
    ckpt.save_policy(d, cfg, agent)
    for f in agent_dir.rglob("*"):  # the array data overwritten with garbage
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"\x00garbage" * 4)
    refused(r"unreadable|could not be restored|non-finite", agent_dir)


def test_every_method_has_one_registered_agent_with_the_trainers_interface():
    assert {m["agent"] for m in config_lib.METHODS.values()} == set(AGENTS) == set(AGENT_CONFIGS)
    for method in config_lib.METHODS:
        cfg = config_lib.load_config(f"configs/{method}.yaml")
        cls = AGENTS[cfg.method["agent"]]
        assert isinstance(cfg.agent, AGENT_CONFIGS[cfg.method["agent"]])
        for name in ("horizon", "discount", "batch_size"):  # what the trainer reads
            assert getattr(cfg.agent, name) > 0, (method, name)
        for name in ("create", "pretrain", "update", "sample_actions", "acting_paths"):
            assert hasattr(cls, name), (method, name)
