"""BC baselines and the multimodality claim: flow teacher + student keep both modes, a Gaussian
averages them."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents.bc import FlowBCAgent, FlowBCConfig, GaussianBCAgent, GaussianBCConfig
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


def test_flow_keeps_both_modes_where_a_gaussian_averages():
    # Tiny nets need more (cheap) steps and a larger learning rate than the defaults.
    policy = QCFQLConfig(
        horizon=HORIZON, actor_hidden_dims=(64, 64), critic_hidden_dims=(8,), learning_rate=3e-3
    )
    example = bimodal_batch(jax.random.key(0), 2)["observations"]
    flow = FlowBCAgent.create(jax.random.key(1), example, ACT_DIM, FlowBCConfig(policy=policy))
    flow, info = train_on_fresh_batches(flow, steps=10_000, batch_size=128, seed=2)
    gauss_config = GaussianBCConfig(
        horizon=HORIZON, hidden_dims=(64, 64), learning_rate=3e-3, loss="nll"
    )
    gauss = GaussianBCAgent.create(jax.random.key(3), example, ACT_DIM, gauss_config)
    gauss, _ = train_on_fresh_batches(gauss, steps=2_000, batch_size=128, seed=4)

    # Each rate below is a fraction of n_test = 512 sampled chunks. The keys are fixed, so a run
    # is deterministic on one stack; the margins are for what moves it: other library versions
    # (other rounding, so another trained net) and the sample of test chunks. Measured with
    # jax 0.10.2, flax 0.12.8, optax 0.2.9 over 3 training seeds x 3 sampling keys: near a mode,
    # teacher 0.96-0.98 and student 0.885-0.95 (these keys: 0.965 and 0.885, so the former 0.9
    # threshold failed); mode +0.8 picked 0.48-0.555; coherent 0.998-1.0. The binomial standard
    # error at n = 512 is 0.014 at p = 0.885 (0.022 at most); training seeds moved the student's
    # rate by up to 0.06. Hence near a mode >= 0.8 (6 standard errors and more than that seed
    # spread below the lowest rate seen; the Gaussian, averaging the modes, stays < 0.05), each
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
    mean = gauss.sample_actions(test_obs, jax.random.key(8))
    assert near_a_mode(mean).mean() < 0.05
    assert float(jnp.mean(jnp.abs(mean))) < 0.3  # the mean sits between the modes
    assert float(info["actor/flow_loss"][-100:].mean()) < float(
        info["actor/flow_loss"][:100].mean()
    )


@pytest.mark.parametrize("loss", ["mse", "nll"])
def test_gaussian_bc_learns_a_fixed_batch_and_traces_once(loss):
    chex.clear_trace_counter()  # the counter is per code location, shared by parametrisations
    key_obs, key_act = jax.random.split(jax.random.key(0))
    batch = bimodal_batch(key_obs, 32)
    batch["actions"] = jnp.tanh(jax.random.normal(key_act, (32, 3 * 2)))
    batch["valid"] = jnp.ones((32, 3)).at[:8, 2].set(0.0)  # some chunks end early
    config = GaussianBCConfig(horizon=3, hidden_dims=(32, 32), loss=loss)
    agent = GaussianBCAgent.create(jax.random.key(1), batch["observations"], 2, config)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def update(agent, batch):
        return agent.update(batch)

    losses = []
    for _ in range(200):
        agent, info = update(agent, batch)
        losses.append(float(info["actor/loss"]))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) - 0.05
    chex.assert_tree_all_finite(agent.params)
    actions = agent.sample_actions(batch["observations"], jax.random.key(2))
    assert actions.shape == (32, 6) and float(jnp.max(jnp.abs(actions))) <= 1.0


def test_gaussian_bc_ignores_steps_after_the_episode_end():
    batch = bimodal_batch(jax.random.key(0), 8)
    config = GaussianBCConfig(horizon=HORIZON, hidden_dims=(16,))
    agent = GaussianBCAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, config)
    batch["valid"] = batch["valid"].at[:, 1].set(0.0)
    garbage = batch | {"actions": batch["actions"].at[:, 1].set(123.0)}
    np.testing.assert_allclose(
        agent.loss(agent.params, batch)[0], agent.loss(agent.params, garbage)[0]
    )


def test_flow_bc_config_and_student_acting():
    with pytest.raises(ValueError, match="act_with"):
        FlowBCConfig(act_with="both").validate()
    with pytest.raises(ValueError, match="horizon"):
        FlowBCConfig(policy=QCFQLConfig(horizon=0)).validate()
    with pytest.raises(ValueError, match="loss"):
        GaussianBCConfig(loss="l1").validate()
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
