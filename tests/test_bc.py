"""The flow BC baseline and the multimodality claim: flow teacher and student keep both modes of
a bimodal demonstration set (where a unimodal Gaussian fit would sit between them)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents.bc import FlowBCAgent, FlowBCConfig
from iil_jax.agents.qc_fql import QCFQLConfig

HORIZON, ACT_DIM, OBS_DIM, MODE = 2, 1, 4, 0.8


def bimodal_batch(key, n):
    """Random states; every chunk is all +0.8 or all -0.8 with equal odds, whatever the state
    (e.g. pivot left or pivot right when wedged)."""
    key_obs, key_sign = jax.random.split(key)
    obs = {"state": jax.random.normal(key_obs, (n, OBS_DIM))}
    sign = jnp.where(jax.random.bernoulli(key_sign, 0.5, (n, 1)), 1.0, -1.0)
    return {
        "observations": obs,
        "actions": MODE * sign * jnp.ones((n, HORIZON * ACT_DIM)),
        "rewards": jnp.zeros((n, HORIZON)),
        "valid": jnp.ones((n, HORIZON)),
        "masks": jnp.ones((n, HORIZON)),
        "next_observations": obs,
        "next_valid": jnp.ones((n,)),
    }


def near_a_mode(chunks, tol=0.2):
    chunks = np.asarray(chunks)
    return np.all(np.abs(chunks - MODE) < tol, -1) | np.all(np.abs(chunks + MODE) < tol, -1)


def train_on_fresh_batches(agent, steps, batch_size, seed):
    """``steps`` updates inside one jitted scan, a new bimodal batch each step."""

    def body(agent, key):
        return agent.update(bimodal_batch(key, batch_size))

    keys = jax.random.split(jax.random.key(seed), steps)
    return jax.jit(lambda a: jax.lax.scan(body, a, keys))(agent)


def test_flow_keeps_both_modes():
    # Tiny nets need more (cheap) steps and a larger learning rate than the defaults.
    policy = QCFQLConfig(
        horizon=HORIZON, actor_hidden_dims=(64, 64), critic_hidden_dims=(8,), learning_rate=3e-3
    )
    example = bimodal_batch(jax.random.key(0), 2)["observations"]
    flow = FlowBCAgent.create(jax.random.key(1), example, ACT_DIM, FlowBCConfig(policy=policy))
    flow, info = train_on_fresh_batches(flow, steps=10_000, batch_size=128, seed=2)

    # Each rate below is a fraction of n_test = 512 sampled chunks. The keys are fixed, so a run
    # is deterministic on one stack; the margins are for what moves it: other library versions
    # (other rounding, so another trained net) and the sample of test chunks. Measured with
    # jax 0.10.2, flax 0.12.8, optax 0.2.9 over 3 training seeds x 3 sampling keys: near a mode,
    # teacher 0.96-0.98 and student 0.885-0.95 (these keys: 0.965 and 0.885, so the former 0.9
    # threshold failed); mode +0.8 picked 0.48-0.555; coherent 0.998-1.0. The binomial standard
    # error at n = 512 is 0.014 at p = 0.885 (0.022 at most); training seeds moved the student's
    # rate by up to 0.06. Hence near a mode >= 0.8 (6 standard errors and more than that seed
    # spread below the lowest rate seen; a Gaussian, averaging the modes, stays < 0.05), each
    # mode 0.3-0.7 (>= 6 standard errors from every measured rate) and coherent > 0.95.
    n_test = 512
    test_obs = bimodal_batch(jax.random.key(5), n_test)["observations"]
    teacher = flow.sample_actions(test_obs, jax.random.key(6))  # act_with="teacher"
    student = flow.policy.sample_actions(test_obs, jax.random.key(7))
    for name, chunks in (("teacher", teacher), ("student", student)):
        assert chunks.shape[0] == n_test
        assert near_a_mode(chunks).mean() >= 0.8, name
        assert 0.3 < float(jnp.mean(chunks[:, 0] > 0)) < 0.7, name  # both modes, not one
        # Chunks are coherent: both steps of a chunk pick the same mode.
        assert float(jnp.mean(jnp.sign(chunks[:, 0]) == jnp.sign(chunks[:, 1]))) > 0.95, name
    assert float(info["actor/flow_loss"][-100:].mean()) < float(
        info["actor/flow_loss"][:100].mean()
    )


def test_flow_bc_config_and_student_acting():
    with pytest.raises(ValueError, match="act_with"):
        FlowBCConfig(act_with="both").validate()
    with pytest.raises(ValueError, match="horizon"):
        FlowBCConfig(policy=QCFQLConfig(horizon=0)).validate()
    policy = QCFQLConfig(horizon=HORIZON, actor_hidden_dims=(16,), critic_hidden_dims=(8,))
    batch = bimodal_batch(jax.random.key(0), 8)
    agent = FlowBCAgent.create(
        jax.random.key(1), batch["observations"], ACT_DIM, FlowBCConfig(policy, act_with="student")
    )
    key = jax.random.key(2)
    np.testing.assert_allclose(
        agent.sample_actions(batch["observations"], key),
        agent.policy.sample_actions(batch["observations"], key),
    )
    trained, info = jax.jit(lambda a, b: a.update(b))(agent, batch)
    chex.assert_trees_all_equal(trained.policy.params["critic"], agent.policy.params["critic"])
    assert "actor/flow_loss" in info
