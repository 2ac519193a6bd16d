"""Pretrained encoders: the file round trip, every encoder of every agent kind set from it,
clear errors for a missing or misfitting file, and the pretraining script end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax import config as config_lib
from iil_jax.agents import FlowBCAgent, FlowBCConfig, QCFQLAgent, QCFQLConfig, SACAgent, SACConfig
from iil_jax.agents.networks import EncoderConfig, ObsEncoder, load_encoder, save_encoder
from iil_jax.training import loop
from tests import _experiments

TINY = EncoderConfig(
    stem_width=4, stage_widths=(4,), norm_groups=2, spatial_features=2, bottleneck_dim=8,
    fusion_dims=(16,),
)  # fmt: skip
OBS = {
    "proprio": jnp.zeros((1, 18)),
    "wrist": jnp.zeros((1, 16, 16, 3), jnp.uint8),
    "side": jnp.zeros((1, 16, 16, 3), jnp.uint8),
}
TINY_OVERRIDES = [
    "env.obs_mode=pixels", "agent.encoder.stem_width=4", "agent.encoder.stage_widths=[4]",
    "agent.encoder.norm_groups=2", "agent.encoder.spatial_features=2",
    "agent.encoder.bottleneck_dim=8", "agent.encoder.fusion_dims=[16]",
]  # fmt: skip


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    """(file, its params): a tiny encoder's weights, every leaf distinct from a fresh init."""
    params = ObsEncoder(TINY).init(jax.random.key(9), OBS)["params"]
    params = jax.tree.map(lambda x: np.asarray(x) + 0.5, params)
    path = save_encoder(tmp_path_factory.mktemp("enc") / "tiny.msgpack", params, {"note": "t"})
    return path, params


def _at(tree, keys):
    for k in keys:
        tree = getattr(tree, k) if not isinstance(tree, dict) else tree[k]
    return tree


@pytest.mark.parametrize("kind", ["qc_fql", "qc_fql_shared", "sac", "bc"])
def test_every_encoder_of_the_agent_starts_from_the_file(kind, encoder_file):
    path, params = encoder_file
    encoder = dataclasses.replace(TINY, init_from=str(path), shared=kind == "qc_fql_shared")
    small = {"actor_hidden_dims": (8,), "critic_hidden_dims": (8,), "horizon": 2}
    if kind == "sac":
        agent = SACAgent.create(
            jax.random.key(0), OBS, 7, SACConfig(hidden_dims=(8,), encoder=encoder)
        )
    elif kind == "bc":
        cfg = FlowBCConfig(policy=QCFQLConfig(**small, encoder=encoder))
        agent = FlowBCAgent.create(jax.random.key(0), OBS, 7, cfg)
    else:
        agent = QCFQLAgent.create(jax.random.key(0), OBS, 7, QCFQLConfig(**small, encoder=encoder))
    loaded = agent.with_pretrained_encoder()
    inner = loaded.policy if kind == "bc" else loaded
    paths = inner.encoder_paths
    assert len(paths) == (1 if kind == "qc_fql_shared" else 4 if kind != "sac" else 3)
    for keys in paths:
        jax.tree.map(np.testing.assert_array_equal, _at(inner, keys), params)
    # what acts reads the file's weights too
    standalone = inner.standalone_params("actor") if kind != "sac" else inner.params["actor"]
    jax.tree.map(np.testing.assert_array_equal, standalone["obs_encoder"], params)


def test_a_bfloat16_file_is_half_the_size_and_loads_as_float32(encoder_file, tmp_path):
    """A file stored in bf16 (to ship it) gives the agent float32 weights equal to the file's
    rounded ones."""
    path, params = encoder_file
    small = save_encoder(tmp_path / "bf16.msgpack", params, {"note": "t"}, dtype="bfloat16")
    assert small.stat().st_size < 0.55 * path.stat().st_size
    assert json.loads(Path(f"{small}.json").read_text())["stored_dtype"] == "bfloat16"
    encoder = dataclasses.replace(TINY, init_from=str(small))
    cfg = QCFQLConfig(actor_hidden_dims=(8,), critic_hidden_dims=(8,), horizon=2, encoder=encoder)
    agent = QCFQLAgent.create(jax.random.key(0), OBS, 7, cfg).with_pretrained_encoder()
    rounded = jax.tree.map(lambda x: np.asarray(x, jnp.bfloat16).astype(np.float32), params)
    for keys in agent.encoder_paths:
        loaded = _at(agent, keys)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(loaded))
        jax.tree.map(np.testing.assert_array_equal, loaded, rounded)
    with pytest.raises(ValueError, match="got 'float16'"):
        save_encoder(tmp_path / "f16.msgpack", params, {}, dtype="float16")


def test_a_file_that_does_not_fit_is_named(encoder_file, tmp_path):
    path, _ = encoder_file
    other = dataclasses.replace(TINY, bottleneck_dim=6, init_from=str(path))
    agent = QCFQLAgent.create(jax.random.key(0), OBS, 7, QCFQLConfig(horizon=2, encoder=other))
    with pytest.raises(ValueError, match=r"init_from: .*tiny\.msgpack has a leaf of shape"):
        agent.with_pretrained_encoder()
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match=r"junk\.msgpack is not an encoder file"):
        load_encoder(junk)


def test_a_run_checks_the_file_before_compiling(encoder_file, tmp_path):
    small_images, _ = encoder_file  # 16 x 16: the spatial kernels do not fit 128 x 128 cameras
    env_obs = {k: jnp.zeros((1, 128, 128, 3), jnp.uint8) for k in ("wrist", "side")}
    params = ObsEncoder(TINY).init(jax.random.key(9), {**OBS, **env_obs})["params"]
    path = save_encoder(tmp_path / "env.msgpack", params, {})
    with pytest.raises(config_lib.ConfigError, match=r"agent\.encoder\.init_from needs env"):
        config_lib.load_config(None, [f"agent.encoder.init_from={path}"])
    with pytest.raises(
        config_lib.ConfigError, match=r"agent\.encoder\.freeze_backbone .*init_from"
    ):
        config_lib.load_config(None, [*TINY_OVERRIDES, "agent.encoder.freeze_backbone=true"])
    missing = config_lib.load_config(
        None, [*TINY_OVERRIDES, f"agent.encoder.init_from={tmp_path}/x"]
    )
    with pytest.raises(config_lib.ConfigError, match=r"agent\.encoder\.init_from: no file"):
        loop.check_pretrained_encoder(missing)
    wrong = config_lib.load_config(
        None, [*TINY_OVERRIDES, f"agent.encoder.init_from={small_images}"]
    )
    with pytest.raises(config_lib.ConfigError, match=r"agent\.encoder\.init_from: .*shape"):
        loop.check_pretrained_encoder(wrong)
    fits = config_lib.load_config(None, [*TINY_OVERRIDES, f"agent.encoder.init_from={path}"])
    loop.check_pretrained_encoder(fits)


@pytest.mark.slow  # ~2.5 min on 2 CPU cores: rendered pixel worlds and a ResNet to compile
def test_the_pretraining_script_writes_an_encoder_a_run_can_load(tmp_path):
    script = _experiments.load("pretrain_encoder")
    out = tmp_path / "enc.msgpack"
    sets = [s for s in TINY_OVERRIDES if s.startswith("agent.")] + ["env.num_envs=2"]
    meta = script.main([
        "--worlds", "2", "--steps", "8", "--every", "2", "--train-steps", "4", "--batch", "4",
        "--log-every", "2", "--holdout", "0.5", "--set", *sets, "--out", str(out),
    ])  # fmt: skip
    assert meta["frames"] == {"train": 4, "held_out": 4}
    assert set(meta["held_out_r2"]) == set(script.TARGETS)
    assert all(np.isfinite(v) for v in meta["held_out_r2"].values())
    assert (tmp_path / "enc.msgpack.json").is_file()
    cfg = config_lib.load_config(None, [*TINY_OVERRIDES, f"agent.encoder.init_from={out}"])
    loop.check_pretrained_encoder(cfg)
