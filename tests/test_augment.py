"""Random-crop augmentation (DrQ / HIL-SERL) of pixel batches, and the pixel updates it feeds."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents import networks as nets
from iil_jax.agents.bc import FlowBCAgent, FlowBCConfig
from iil_jax.agents.qc_fql import QCFQLAgent, QCFQLConfig
from iil_jax.agents.sac import SACAgent, SACConfig

PAD, SIZE, ACT_DIM = 4, 16, 7
# One strided stage: a 16x16 image ends as a 2x2 map, and compiling stays a few seconds.
ENCODER = nets.EncoderConfig(
    stem_width=4, stage_widths=(4,), norm_groups=2, spatial_features=2,
    bottleneck_dim=8, fusion_dims=(16,),
)  # fmt: skip


def images(key, n, size=SIZE, dtype=jnp.uint8):
    return jax.random.randint(key, (n, size, size, 3), 0, 256).astype(dtype)


def pixel_obs(key, n):
    key_wrist, key_side, key_proprio = jax.random.split(key, 3)
    return {
        "proprio": jax.random.normal(key_proprio, (n, 18)),
        "wrist": images(key_wrist, n),
        "side": images(key_side, n),
    }


def pixel_batch(key, n, horizon):
    """A chunk batch in :func:`iil_jax.data.replay.sample_chunks`' format, pixel observations."""
    key_obs, key_next, key_act, key_rew = jax.random.split(key, 4)
    return {
        "observations": pixel_obs(key_obs, n),
        "next_observations": pixel_obs(key_next, n),
        "actions": jax.random.uniform(key_act, (n, horizon * ACT_DIM), minval=-1, maxval=1),
        "rewards": jax.random.uniform(key_rew, (n, horizon)),
        "valid": jnp.ones((n, horizon)),
        "masks": jnp.ones((n, horizon)),
        "next_valid": jnp.ones((n,)),
    }


def crop_offsets(original, cropped, pad=PAD):
    """For each image, every (dy, dx) whose window of the edge-padded original equals the crop."""
    original, cropped = np.asarray(original), np.asarray(cropped)
    padded = np.pad(original, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    h, w = original.shape[1:3]
    return [
        [
            (dy, dx)
            for dy in range(2 * pad + 1)
            for dx in range(2 * pad + 1)
            if np.array_equal(padded[i, dy : dy + h, dx : dx + w], cropped[i])
        ]
        for i in range(len(original))
    ]


@pytest.mark.parametrize("dtype", [jnp.uint8, jnp.float32])
def test_crops_are_shifts_of_the_edge_padded_image(dtype):
    original = images(jax.random.key(0), 32, dtype=dtype)
    cropped = jax.jit(nets.random_crop, static_argnums=2)(jax.random.key(1), original, PAD)
    assert cropped.dtype == dtype and cropped.shape == original.shape
    offsets = crop_offsets(original, cropped)
    # random content: exactly one window matches, so the crop is a pure shift (no resampling)
    assert all(len(o) == 1 for o in offsets), offsets
    # some crops reach into the padding, which then repeats the border pixels
    assert any(max(abs(dy - PAD), abs(dx - PAD)) == PAD for ((dy, dx),) in offsets)


def test_every_sample_draws_its_own_shift_over_the_whole_range():
    original = images(jax.random.key(0), 256)
    cropped = nets.random_crop(jax.random.key(1), original, PAD)
    offsets = [o for (o,) in crop_offsets(original, cropped)]
    dys, dxs = zip(*offsets, strict=True)
    assert set(dys) == set(dxs) == set(range(2 * PAD + 1))  # -4..4 px on both axes
    assert len(set(offsets)) > 60  # of 81: samples do not share one shift
    # the same image repeated is still shifted differently per sample
    same = jnp.broadcast_to(original[:1], original.shape)
    assert (
        len({o for (o,) in crop_offsets(same, nets.random_crop(jax.random.key(2), same, PAD))}) > 1
    )


def test_deterministic_for_a_key_and_identity_without_padding():
    original = images(jax.random.key(0), 8)
    crop = jax.jit(nets.random_crop, static_argnums=2)
    np.testing.assert_array_equal(
        crop(jax.random.key(1), original, PAD), crop(jax.random.key(1), original, PAD)
    )
    assert not np.array_equal(
        crop(jax.random.key(1), original, PAD), crop(jax.random.key(2), original, PAD)
    )
    assert nets.random_crop(jax.random.key(1), original, 0) is original
    batch = pixel_batch(jax.random.key(3), 4, 2)
    chex.assert_trees_all_equal(nets.augment_batch(jax.random.key(4), batch, ENCODER, 0), batch)


def test_vectorised_not_unrolled_per_sample():
    """The traced program does not grow with the batch: one vmapped slice, no Python loop."""

    def size(n):
        x = jnp.zeros((n, SIZE, SIZE, 3), jnp.uint8)
        return len(
            jax.make_jaxpr(nets.random_crop, static_argnums=2)(jax.random.key(0), x, PAD).eqns
        )

    assert size(2) == size(64)


def test_batch_augmentation_crops_each_camera_and_both_observations_independently():
    obs = pixel_obs(jax.random.key(0), 64)
    obs["side"] = obs["wrist"]  # same pixels in both cameras and in both observations
    batch = {"observations": obs, "next_observations": obs, "actions": jnp.zeros((64, 7))}
    out = jax.jit(lambda k, b: nets.augment_batch(k, b, ENCODER, PAD))(jax.random.key(1), batch)
    crops = {
        (name, cam): [o for (o,) in crop_offsets(obs[cam], out[name][cam])]
        for name in ("observations", "next_observations")
        for cam in ("wrist", "side")
    }
    firsts = [tuple(v) for v in crops.values()]
    assert len(set(firsts)) == 4  # four independent draws
    for name in ("observations", "next_observations"):
        assert out[name]["wrist"].dtype == jnp.uint8
        np.testing.assert_array_equal(out[name]["proprio"], obs["proprio"])
    np.testing.assert_array_equal(out["actions"], batch["actions"])
    assert nets.augment_observations(jax.random.key(2), obs, ("top",), PAD) == obs


def test_state_batches_pass_through_at_no_cost():
    batch = {
        "observations": {"state": jnp.ones((4, 41))},
        "next_observations": {"state": jnp.zeros((4, 41))},
        "actions": jnp.zeros((4, 7)),
    }
    out = nets.augment_batch(jax.random.key(0), batch, ENCODER, PAD)
    chex.assert_trees_all_equal(out, batch)
    jaxpr = jax.make_jaxpr(lambda k, b: nets.augment_batch(k, b, ENCODER, PAD))(
        jax.random.key(0), batch
    )
    assert not jaxpr.eqns  # not even a key split: state runs compile exactly what they did


AGENTS = {
    "qc_fql": lambda pad: (QCFQLAgent, QCFQLConfig(
        horizon=2, flow_steps=2, actor_hidden_dims=(16,), critic_hidden_dims=(16,),
        augment_pad=pad, encoder=ENCODER,
    ), 2),
    "sac": lambda pad: (SACAgent, SACConfig(
        hidden_dims=(16,), augment_pad=pad, encoder=ENCODER
    ), 1),
    "flow_bc": lambda pad: (FlowBCAgent, FlowBCConfig(QCFQLConfig(
        horizon=2, flow_steps=2, actor_hidden_dims=(16,), critic_hidden_dims=(16,),
        augment_pad=pad, encoder=ENCODER,
    )), 2),
}  # fmt: skip


SLOW = pytest.mark.slow  # ~10-30 s each on 2 CPU cores; QC-FQL and SAC stay in the fast suite


@pytest.mark.parametrize(
    "name",
    ["qc_fql", "sac", pytest.param("flow_bc", marks=SLOW)],
)
def test_pixel_updates_stay_finite_and_trace_once(name):
    chex.clear_trace_counter()  # the counter is per code location, shared by parametrisations
    cls, config, horizon = AGENTS[name](PAD)
    batch = pixel_batch(jax.random.key(0), 4, horizon)
    agent = cls.create(jax.random.key(1), batch["observations"], ACT_DIM, config)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def update(agent, batch):
        return agent.update(batch)

    infos = []
    for i in range(3):  # fresh batches, same shapes: no retrace
        agent, info = update(agent, pixel_batch(jax.random.key(10 + i), 4, horizon))
        infos.append(info)
    state = [x for x in jax.tree.leaves(agent) if not jnp.issubdtype(x.dtype, jax.dtypes.prng_key)]
    chex.assert_tree_all_finite((infos, state))
    actions = agent.sample_actions(batch["observations"], jax.random.key(2))
    assert actions.shape == (4, horizon * ACT_DIM)
    assert bool(jnp.all(jnp.isfinite(actions))) and float(jnp.max(jnp.abs(actions))) <= 1.0


def test_updates_crop_inside_jit_with_the_agents_rng():
    """The crops are drawn inside the jitted update from the agent's own key: one key gives
    one crop, another key another (none without padding), and every update advances the key."""
    batch = pixel_batch(jax.random.key(0), 4, 2)
    crop = jax.jit(lambda k, b, pad: nets.augment_batch(k, b, ENCODER, pad), static_argnums=2)
    for pad in (0, PAD):
        once = crop(jax.random.key(1), batch, pad)
        chex.assert_trees_all_equal(once, crop(jax.random.key(1), batch, pad))
        other = crop(jax.random.key(7), batch, pad)
        moved = not np.array_equal(once["observations"]["wrist"], other["observations"]["wrist"])
        assert moved == (pad > 0), pad
    update = jax.jit(lambda a, b: a.update(b))
    for name in ("qc_fql", "sac"):
        cls, config, horizon = AGENTS[name](PAD)
        batch = pixel_batch(jax.random.key(0), 4, horizon)
        agent = cls.create(jax.random.key(1), batch["observations"], ACT_DIM, config)
        stepped, _ = update(agent, batch)
        assert not jnp.array_equal(jax.random.key_data(stepped.rng), jax.random.key_data(agent.rng))


@SLOW
@pytest.mark.parametrize("name", ["sac", "flow_bc"])  # QC-FQL's: tests/test_qc_fql.py
def test_a_frozen_backbone_stays_as_it_was_in_every_agent(name):
    """`encoder.freeze_backbone` in SAC (actor and critic encoders) and BC: updates leave every
    online ResNet weight exactly as it was, and a target critic's copy equal up to rounding."""
    cls, config, horizon = AGENTS[name](PAD)
    frozen = dataclasses.replace(ENCODER, freeze_backbone=True)
    if name == "flow_bc":
        config = dataclasses.replace(
            config, policy=dataclasses.replace(config.policy, encoder=frozen)
        )
    else:
        config = dataclasses.replace(config, encoder=frozen)
    agent = cls.create(jax.random.key(1), pixel_obs(jax.random.key(0), 1), ACT_DIM, config)
    update = jax.jit(lambda a, b: a.update(b))
    after = agent
    for i in range(2):
        after, _ = update(after, pixel_batch(jax.random.key(10 + i), 4, horizon))

    def backbone(tree):
        flat = jax.tree_util.tree_flatten_with_path(tree)[0]
        return {
            jax.tree_util.keystr(p): v for p, v in flat if "backbone" in jax.tree_util.keystr(p)
        }

    old, new = backbone(agent), backbone(after)
    assert len(old) > 0 and old.keys() == new.keys()
    for path, value in old.items():
        if "target" in path:
            np.testing.assert_allclose(new[path], value, rtol=1e-6, atol=1e-7, err_msg=path)
        else:
            np.testing.assert_array_equal(new[path], value, err_msg=path)
    heads = lambda tree: [v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]
                          if "fusion" in jax.tree_util.keystr(p)]  # fmt: skip
    assert any(not np.array_equal(a, b) for a, b in zip(heads(agent), heads(after), strict=True))
