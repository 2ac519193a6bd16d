"""SAC (HIL-SERL baseline): tanh-Gaussian density, one-step target, stop-gradients, learning."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents.sac import SACAgent, SACConfig, tanh_gaussian_sample
from iil_jax.data import replay
from tests.test_qc_fql import sample
from tests.test_replay import fill, make_history, reference_chunk

ACT_DIM = 2


def tiny_config(**overrides) -> SACConfig:
    return SACConfig(**{"hidden_dims": (32, 32), **overrides})


@pytest.fixture(scope="module")
def buffer_and_history():
    history = make_history(num_envs=4, steps=40, seed=11)
    return fill(history, 4 * 24), history


def test_config_validation_names_the_field():
    for field, value in [
        ("hidden_dims", ()), ("critic_agg", "max"), ("discount", 0.0), ("tau", 2.0),
        ("init_temperature", 0.0), ("num_critics", 0), ("activation", "nope"),
        ("critic_actor_ratio", 0),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=field):
            tiny_config(**{field: value}).validate()
    with pytest.raises(ValueError, match="log_std_min"):
        tiny_config(log_std_min=3.0).validate()
    SACConfig().validate()


def test_tanh_gaussian_log_prob_is_the_change_of_variables():
    key_mean, key_std, key_sample = jax.random.split(jax.random.key(0), 3)
    mean = jax.random.normal(key_mean, (256, 3))
    log_std = 0.5 * jax.random.normal(key_std, (256, 3))
    actions, logp = tanh_gaussian_sample(key_sample, mean, log_std)
    a = np.asarray(actions, np.float64)
    u = np.arctanh(a)
    std = np.exp(np.asarray(log_std, np.float64))
    gauss = -0.5 * ((u - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi)
    expected = np.sum(gauss - np.log(1.0 - a**2), axis=-1)
    keep = np.all(np.abs(a) < 0.999, axis=-1)  # arctanh of saturated floats is imprecise
    np.testing.assert_allclose(np.asarray(logp)[keep], expected[keep], rtol=1e-3, atol=1e-3)
    assert bool(jnp.all(jnp.isfinite(logp)))
    assert float(jnp.max(jnp.abs(actions))) <= 1.0


def test_one_step_target_matches_python_loop(buffer_and_history):
    buffer, history = buffer_and_history
    config = tiny_config(discount=0.9, backup_entropy=True, num_critics=3)
    steps, rows, num_envs = history["rewards"].shape[0], buffer.rows, buffer.num_envs
    ages, envs = (a.ravel() for a in np.meshgrid(np.arange(rows), np.arange(num_envs)))
    gather = jax.jit(replay.gather_chunks, static_argnums=(3, 4))
    batch = gather(buffer, jnp.asarray(ages), jnp.asarray(envs), 1, 0.9)
    agent = SACAgent.create(jax.random.key(0), batch["observations"], ACT_DIM, config)
    target_params = jax.tree.map(lambda x: x - 0.1, agent.params["critic"])
    next_actions = jnp.tanh(jax.random.normal(jax.random.key(1), (ages.size, ACT_DIM)))
    next_logp = jax.random.normal(jax.random.key(2), (ages.size,))
    target, weight = agent.critic_target(target_params, batch, next_actions, next_logp, 0.3)
    critic_apply = jax.jit(agent.critic_net.apply)  # one compile, not one per sample
    for n, (age, env) in enumerate(zip(ages, envs, strict=True)):
        ref = reference_chunk(history, env, steps - 1 - age, 1, 0.9, rows, buffer.final_capacity)
        assert float(weight[n]) == ref["next_valid"]
        if not ref["next_valid"]:
            continue
        expected = ref["rewards"][0]
        if not history["terminated"][steps - 1 - age, env]:
            next_obs = {"state": jnp.asarray(ref["next_observations"])[None]}
            qs = critic_apply({"params": target_params}, next_obs, next_actions[n][None])
            expected += 0.9 * (float(jnp.min(qs)) - 0.3 * float(next_logp[n]))
        np.testing.assert_allclose(float(target[n]), expected, rtol=1e-5, atol=1e-5)


def _is_zero(tree) -> bool:
    return all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(tree))


def test_stop_gradients_are_exact(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 16, 1)
    agent = SACAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    key = jax.random.key(2)

    @jax.jit
    def all_grads(params):
        names = ("critic", "actor", "temperature")
        return {
            n: jax.grad(lambda p, n=n: agent.loss_terms(p, batch, key)[0][n])(params) for n in names
        }

    grads = all_grads(agent.params)
    assert _is_zero(grads["actor"]["critic"]) and _is_zero(grads["actor"]["temperature"])
    assert not _is_zero(grads["actor"]["actor"])
    assert _is_zero(grads["critic"]["actor"]) and _is_zero(grads["critic"]["temperature"])
    assert not _is_zero(grads["critic"]["critic"])
    assert _is_zero(grads["temperature"]["actor"]) and _is_zero(grads["temperature"]["critic"])
    assert not _is_zero(grads["temperature"]["temperature"])


def test_updates_learn_and_trace_once(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 32, 1)
    agent = SACAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    assert agent.target_entropy == -ACT_DIM / 2
    np.testing.assert_allclose(float(jnp.exp(agent.params["temperature"]["log_alpha"])), 1e-2)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def update(agent, batch):
        return agent.update(batch)

    history = []
    for _ in range(300):
        agent, info = update(agent, batch)
        history.append(info)
    history = jax.tree.map(lambda *xs: np.stack(xs), *history)
    chex.assert_tree_all_finite(history)
    chex.assert_tree_all_finite((agent.params, agent.target_critic, agent.opt_state))
    assert history["critic/loss"][-20:].mean() < 0.8 * history["critic/loss"][:10].mean()
    # Policy improvement: the actor's actions score above the data's under the same critic.
    assert history["actor/q_mean"][-20:].mean() > history["critic/q_mean"][-20:].mean()
    # Temperature follows the entropy constraint: up while entropy is below target, else down
    # (checked on the first step, where Adam's move is exactly -lr * sign(gradient)).
    entropy, temperature = history["actor/entropy"], history["actor/temperature"]
    assert np.sign(temperature[1] - temperature[0]) == np.sign(agent.target_entropy - entropy[0])
    actions = agent.sample_actions(batch["observations"], jax.random.key(2))
    assert actions.shape == (32, ACT_DIM) and float(jnp.max(jnp.abs(actions))) <= 1.0
    greedy = agent.sample_actions(batch["observations"], jax.random.key(3), deterministic=True)
    np.testing.assert_allclose(
        greedy, agent.sample_actions(batch["observations"], jax.random.key(4), deterministic=True)
    )


def test_the_actor_steps_once_per_critic_actor_ratio_critic_steps(buffer_and_history):
    """HIL-SERL's ratio 2: the critic steps every update, actor and temperature every second
    one (after a critic-only step), exactly as a critic-only update followed by a full one."""
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 16, 1)
    two = SACAgent.create(jax.random.key(1), batch["observations"], ACT_DIM,
                          tiny_config(critic_actor_ratio=2))  # fmt: skip
    one = two.replace(config=tiny_config())
    step = jax.jit(lambda agent, critic_only=False: agent.update(batch, critic_only),
                   static_argnums=1)  # fmt: skip
    first = step(two)[0]
    chex.assert_trees_all_equal((first.params["actor"], first.params["temperature"]),
                                (two.params["actor"], two.params["temperature"]))  # fmt: skip
    chex.assert_trees_all_equal(first.opt_state["actor"], two.opt_state["actor"])
    assert not _is_zero(jax.tree.map(jnp.subtract, first.params["critic"], two.params["critic"]))
    second = step(first)[0]
    expected = step(step(one, True)[0])[0]  # critic-only, then a joint step
    chex.assert_trees_all_close(second.params, expected.params, rtol=1e-5, atol=1e-6)
    assert not _is_zero(jax.tree.map(jnp.subtract, second.params["actor"], two.params["actor"]))


def test_rejects_chunked_batches(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 8, 3)
    agent = SACAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    with pytest.raises(ValueError, match="horizon=1"):
        agent.update(batch)
