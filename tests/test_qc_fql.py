"""QC-FQL: chunked TD target vs a Python loop, Euler sampler, stop-gradients, learning, tracing."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.agents.networks import EncoderConfig
from iil_jax.agents.qc_fql import QCFQLAgent, QCFQLConfig
from iil_jax.data import replay
from tests.test_replay import fill, make_history, reference_chunk

ACT_DIM = 2  # make_history stores 2-d actions


def tiny_config(**overrides) -> QCFQLConfig:
    base = dict(horizon=3, flow_steps=5, actor_hidden_dims=(32, 32), critic_hidden_dims=(32, 32))
    return QCFQLConfig(**{**base, **overrides})


@pytest.fixture(scope="module")
def buffer_and_history():
    history = make_history(num_envs=4, steps=40, seed=7)
    return fill(history, 4 * 24), history


def sample(buffer, key, n, horizon, gamma=0.99):
    """A chunk batch with observations and actions rescaled to network-friendly ranges (the
    test history stores raw time / episode counters in them)."""
    batch = jax.jit(replay.sample_chunks, static_argnums=(2, 3, 4))(buffer, key, n, horizon, gamma)
    scale = lambda x: jnp.tanh(x / 20.0)
    batch["actions"] = scale(batch["actions"])
    batch["observations"] = jax.tree.map(scale, batch["observations"])
    batch["next_observations"] = jax.tree.map(scale, batch["next_observations"])
    return batch


def test_config_validation_names_the_field():
    for field, value in [
        ("horizon", 0), ("flow_steps", 0), ("q_agg", "max"), ("discount", 1.5), ("tau", 0.0),
        ("alpha", -1.0), ("num_critics", 0), ("actor_hidden_dims", (0,)), ("activation", "nope"),
        ("learning_rate", 0.0), ("augment_pad", -1), ("mlp_dtype", "float16"),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=field):
            tiny_config(**{field: value}).validate()
    with pytest.raises(ValueError, match=r"encoder\.stage_widths"):
        tiny_config(encoder=EncoderConfig(stage_widths=(3,))).validate()
    QCFQLConfig().validate()


def test_chunked_target_matches_python_loop(buffer_and_history):
    buffer, history = buffer_and_history
    horizon, sampler_gamma = 4, 0.5  # the agent must use its own discount, not the sampler's
    config = tiny_config(horizon=horizon, discount=0.9, num_critics=3, q_agg="min")
    steps, rows, num_envs = history["rewards"].shape[0], buffer.rows, buffer.num_envs
    ages, envs = (a.ravel() for a in np.meshgrid(np.arange(rows), np.arange(num_envs)))
    gather = jax.jit(replay.gather_chunks, static_argnums=(3, 4))
    batch = gather(buffer, jnp.asarray(ages), jnp.asarray(envs), horizon, sampler_gamma)
    agent = QCFQLAgent.create(jax.random.key(0), batch["observations"], ACT_DIM, config)
    # A target network distinct from the online critic, to catch a swapped argument.
    target_params = jax.tree.map(lambda x: x + 0.1, agent.params["critic"])
    next_actions = jax.random.uniform(
        jax.random.key(1), (ages.size, horizon * ACT_DIM), minval=-1, maxval=1
    )
    target, weight = agent.critic_target(target_params, batch, next_actions)
    kept = 0
    critic_apply = jax.jit(agent.critic_net.apply)  # one compile, not one per sample
    for n, (age, env) in enumerate(zip(ages, envs, strict=True)):
        t = steps - 1 - age
        ref = reference_chunk(history, env, t, horizon, sampler_gamma, rows, buffer.final_capacity)
        expected_weight = ref["valid"][-1] * ref["next_valid"]
        assert float(weight[n]) == expected_weight
        if not expected_weight:
            continue
        kept += 1
        ret = sum(0.9**k * ref["rewards"][k] for k in range(horizon))
        expected = ret
        if ref["masks"][-1]:  # no success inside the chunk: bootstrap (time-outs included)
            next_obs = {"state": jnp.asarray(ref["next_observations"])[None]}
            qs = critic_apply({"params": target_params}, next_obs, next_actions[n][None])
            expected += 0.9**horizon * float(jnp.min(qs))
        np.testing.assert_allclose(float(target[n]), expected, rtol=1e-5, atol=1e-5)
    assert 0 < kept < ages.size  # some chunks are weighted out, some kept
    assert bool(jnp.all(jnp.isfinite(target)))


@pytest.mark.parametrize("unroll", [False, True])  # True: the accelerators' default
def test_euler_sampler_matches_python_loop(buffer_and_history, unroll):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 8, 3)
    config = dataclasses.replace(tiny_config(), unroll_flow=unroll)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, config)
    noise = 2.0 * jax.random.normal(jax.random.key(2), (8, agent.chunk_dim))
    out = jax.jit(agent.euler_sample)(agent.params["flow"], batch["observations"], noise)
    x, steps = np.asarray(noise), agent.config.flow_steps
    velocity = jax.jit(agent.flow_net.apply)  # the plain __call__: encoder + MLP every step
    for i in range(steps):
        t = np.full((8, 1), i / steps, np.float32)
        v = velocity({"params": agent.params["flow"]}, batch["observations"], x, t)
        x = x + np.asarray(v) / steps
    np.testing.assert_allclose(out, np.clip(x, -1, 1), rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(out))) <= 1.0
    key = jax.random.key(3)
    teacher = jax.jit(lambda a, o, k: a.sample_teacher(o, k))(agent, batch["observations"], key)
    np.testing.assert_allclose(
        teacher,
        jax.jit(agent.euler_sample)(
            agent.params["flow"],
            batch["observations"],
            jax.random.normal(key, (8, agent.chunk_dim)),
        ),
        rtol=1e-6,
        atol=1e-6,
    )


def _is_zero(tree) -> bool:
    return all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(tree))


def test_stop_gradients_are_exact(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 16, 3)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    # Move the target away from the critic so the TD error is non-trivial.
    agent = agent.replace(target_critic=jax.tree.map(lambda x: 1.1 * x, agent.target_critic))
    key = jax.random.key(2)

    @jax.jit
    def all_grads(params):
        terms = ("q", "distill", "critic", "flow")
        return {
            t: jax.grad(lambda p, t=t: agent.loss_terms(p, batch, key)[0][t])(params) for t in terms
        }

    grads = all_grads(agent.params)
    q_grads = grads["q"]
    assert _is_zero(q_grads["critic"]), "actor's -Q must not train the critic"
    assert _is_zero(q_grads["flow"])
    assert not _is_zero(q_grads["actor"])
    distill_grads = grads["distill"]
    assert _is_zero(distill_grads["flow"]), "the teacher target must be stop-gradient"
    assert _is_zero(distill_grads["critic"])
    assert not _is_zero(distill_grads["actor"])
    critic_grads = grads["critic"]
    assert _is_zero(critic_grads["actor"]), "the TD target must not train the student"
    assert _is_zero(critic_grads["flow"])
    assert not _is_zero(critic_grads["critic"])
    flow_grads = grads["flow"]
    assert _is_zero(flow_grads["actor"]) and _is_zero(flow_grads["critic"])
    assert not _is_zero(flow_grads["flow"])


@pytest.mark.parametrize("mlp_dtype", ["float32", "bfloat16"])
def test_updates_reduce_losses_and_trace_once(buffer_and_history, mlp_dtype):
    """Learning, and the same with bf16 MLPs over float32 parameters (a GPU speed option)."""
    chex.clear_trace_counter()  # the counter is per function, and each case traces its own
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 32, 3)
    config = tiny_config(mlp_dtype=mlp_dtype)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, config)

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
    ratios = {"critic/loss": 0.8, "actor/flow_loss": 0.7, "actor/distill_loss": 0.5}
    ratios["actor/data_mse"] = 0.85  # the student imitates the data, though Q pulls it away
    for name, ratio in ratios.items():
        first, last = history[name][:10].mean(), history[name][-20:].mean()
        assert last < ratio * first, (name, first, last)
    # The student climbs the critic: Q of its own chunks ends above Q of the data chunks.
    assert history["actor/q_mean"][-20:].mean() > history["critic/q_mean"][-20:].mean()
    assert int(agent.step) == 300
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(agent.params))
    actions = agent.sample_actions(batch["observations"], jax.random.key(2))
    assert actions.shape == (32, 3 * ACT_DIM) and float(jnp.max(jnp.abs(actions))) <= 1.0


def test_scan_of_updates_equals_sequential_updates(buffer_and_history):
    buffer, _ = buffer_and_history
    batches = jax.vmap(lambda k: sample(buffer, k, 8, 3))(jax.random.split(jax.random.key(0), 4))
    first = jax.tree.map(lambda x: x[0], batches)
    agent = QCFQLAgent.create(jax.random.key(1), first["observations"], ACT_DIM, tiny_config())
    scanned, infos = jax.jit(lambda a, b: jax.lax.scan(lambda c, x: c.update(x), a, b))(
        agent, batches
    )
    sequential = agent
    update = jax.jit(lambda a, b: a.update(b))
    for i in range(4):
        sequential, _ = update(sequential, jax.tree.map(lambda x, i=i: x[i], batches))
    chex.assert_trees_all_close(scanned.params, sequential.params, rtol=1e-4, atol=1e-5)
    assert infos["critic/loss"].shape == (4,)


def test_one_step_td_ablation_and_normalised_q(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 16, 1)
    config = tiny_config(horizon=1, normalize_q_loss=True, q_agg="min")
    before = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, config)
    agent, info = jax.jit(lambda a, b: a.update(b))(before, batch)
    assert agent.sample_actions(batch["observations"], jax.random.key(2)).shape == (16, ACT_DIM)
    # -Q / mean|Q| against Q recomputed here for the student's chunk on the same noise (the
    # update's keys: rng -> (aug, loss), loss -> (flow, distill, next))
    params, obs = before.params, batch["observations"]
    key_distill = jax.random.split(jax.random.split(before.rng, 3)[2], 3)[1]
    z = jax.random.normal(key_distill, batch["actions"].shape)
    chunk = jnp.clip(before.actor_net.apply({"params": params["actor"]}, obs, z), -1.0, 1.0)
    feats = before.critic_net.apply({"params": params["critic"]}, obs, method="encode")
    q = before.critic_net.apply({"params": params["critic"]}, feats, chunk, method="heads")
    q = np.asarray(q).mean(axis=0)
    np.testing.assert_allclose(info["actor/q_scale"], 1.0 / np.abs(q).mean(), rtol=1e-4)
    np.testing.assert_allclose(info["actor/q_loss"], -q.mean() / np.abs(q).mean(), rtol=1e-4)
    assert abs(float(info["actor/q_scale"]) - 1.0) > 1e-3  # the check above is not trivial


def test_rejects_batches_of_another_horizon(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 8, 2)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    with pytest.raises(ValueError, match="horizon=3"):
        agent.update(batch)


def test_pretrain_leaves_the_critic_alone(buffer_and_history):
    buffer, _ = buffer_and_history
    batch = sample(buffer, jax.random.key(0), 16, 3)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], ACT_DIM, tiny_config())
    trained, info = jax.jit(lambda a, b: a.pretrain(b))(agent, batch)
    chex.assert_trees_all_equal(trained.params["critic"], agent.params["critic"])
    chex.assert_trees_all_equal(trained.target_critic, agent.target_critic)
    chex.assert_trees_all_equal(trained.opt_state["critic"], agent.opt_state["critic"])
    assert not np.allclose(
        jax.tree.leaves(trained.params["flow"])[0], jax.tree.leaves(agent.params["flow"])[0]
    )
    assert set(info) >= {"actor/flow_loss", "actor/distill_loss", "actor/loss"}


TINY_ENCODER = EncoderConfig(
    stem_width=4, stage_widths=(4,), norm_groups=2, spatial_features=2, bottleneck_dim=8,
    fusion_dims=(16,),
)  # fmt: skip


def pixel_batch(n: int = 4, horizon: int = 2, size: int = 16):
    """A chunk batch of uint8 two-camera observations sampled from a filled buffer."""
    num_envs, steps = 2, 12
    rng = np.random.default_rng(0)
    obs = {
        "proprio": rng.normal(size=(steps, num_envs, 18)).astype(np.float32),
        "wrist": rng.integers(0, 256, (steps, num_envs, size, size, 3), dtype=np.uint8),
        "side": rng.integers(0, 256, (steps, num_envs, size, size, 3), dtype=np.uint8),
    }
    history = {
        "observations": obs,
        "next_observations": obs,
        "actions": rng.uniform(-1, 1, (steps, num_envs, 7)).astype(np.float32),
        "rewards": np.zeros((steps, num_envs), np.float32),
        "terminated": np.zeros((steps, num_envs), bool),
        "truncated": np.arange(steps)[:, None].repeat(num_envs, 1) == 5,
        "intervened": np.zeros((steps, num_envs), bool),
    }
    buffer = replay.insert_sequence(
        replay.init(jax.tree.map(lambda x: x[0], history), num_envs * 16), history
    )
    return jax.jit(replay.sample_chunks, static_argnums=(2, 3, 4))(
        buffer, jax.random.key(0), n, horizon, 0.99
    )


def _convolutions(jaxpr) -> int:
    """Convolutions in a jaxpr, nested calls included: the encoder's work per update."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "conv_general_dilated"
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            count += _convolutions(sub)
    return count


def test_a_shared_encoder_learns_from_teacher_and_critic_in_fewer_passes():
    """With `encoder.shared`, one encoder is trained by the flow and TD losses (not by the
    student's), the update runs under half the convolutions of one encoder per network, and
    the stand-alone student (what acts and is exported) is the encoder composed with its head."""
    batch = pixel_batch()
    shared = tiny_config(
        horizon=2, flow_steps=2, encoder=dataclasses.replace(TINY_ENCODER, shared=True)
    )
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], 7, shared)
    assert set(agent.params) == {"encoder", "flow", "actor", "critic"}
    assert "obs_encoder" not in agent.params["actor"] and "pixels" in agent.params["encoder"]
    assert agent.acting_paths == (("params", "actor"), ("params", "encoder"))
    agent = agent.replace(target_critic=jax.tree.map(lambda x: 1.1 * x, agent.target_critic))
    key = jax.random.key(2)

    @jax.jit
    def encoder_grads(params):
        terms = ("q", "distill", "critic", "flow")
        grad = lambda t: jax.grad(lambda p: agent.loss_terms(p, batch, key)[0][t])(params)
        return {t: grad(t)["encoder"] for t in terms}

    grads = encoder_grads(agent.params)
    assert _is_zero(grads["q"]) and _is_zero(grads["distill"]), "the student reads sg(features)"
    assert not _is_zero(grads["critic"]) and not _is_zero(grads["flow"])

    own = QCFQLAgent.create(
        jax.random.key(1),
        batch["observations"],
        7,
        dataclasses.replace(shared, encoder=TINY_ENCODER),
    )
    passes = {
        name: _convolutions(jax.make_jaxpr(lambda a, b: a.update(b))(a, batch).jaxpr)
        for name, a in (("shared", agent), ("own", own))
    }
    # forward and backward: 5 encoder passes and 3 backward ones against 2 and 1
    assert passes["shared"] < 0.5 * passes["own"], passes

    obs, z = batch["observations"], jax.random.normal(key, (4, agent.chunk_dim))
    heads = agent.networks(heads=True)[1]
    features = agent.encoder_net.apply({"params": agent.params["encoder"]}, obs)
    composed = heads.apply({"params": agent.params["actor"]}, {"features": features}, z)
    standalone = agent.actor_net.apply({"params": agent.standalone_params("actor")}, obs, z)
    np.testing.assert_allclose(standalone, composed, rtol=1e-6, atol=1e-6)

    with pytest.raises(ValueError, match=r"encoder\.shared needs pixel"):
        QCFQLAgent.create(key, {"state": jnp.zeros((2, 5))}, 7, shared)


@pytest.mark.parametrize(
    "shared", [pytest.param(False, marks=pytest.mark.slow), True]
)  # per network: ~40 s on 2 CPU cores
def test_a_frozen_backbone_keeps_its_weights_and_runs_no_backward_pass(shared):
    """`encoder.freeze_backbone`: an update leaves every ResNet weight exactly as it was and
    still trains the spatial kernels, bottlenecks and fusion; its program holds no backward
    convolution, so it runs only the forward passes of the trainable backbone's update."""
    batch = pixel_batch()
    encoder = dataclasses.replace(TINY_ENCODER, shared=shared)
    configs = {
        frozen: tiny_config(
            horizon=2, flow_steps=2, encoder=dataclasses.replace(encoder, freeze_backbone=frozen)
        )
        for frozen in (False, True)
    }
    agents = {f: QCFQLAgent.create(jax.random.key(1), batch["observations"], 7, c)
              for f, c in configs.items()}  # fmt: skip
    before = agents[True]
    after, _ = jax.jit(lambda a, b: a.update(b))(before, batch)

    def leaves(params, in_backbone):
        flat = jax.tree_util.tree_flatten_with_path(params)[0]
        return [v for p, v in flat if ("backbone" in jax.tree_util.keystr(p)) == in_backbone]

    fixed = leaves(before.params, True)
    assert len(fixed) > 0 and len(fixed) == len(leaves(after.params, True))
    for old, new in zip(fixed, leaves(after.params, True), strict=True):
        np.testing.assert_array_equal(old, new)
    heads = ("spatial_wrist", "proj_wrist", "fusion")
    changed = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    pixel_keys = lambda params: [
        v for p, v in jax.tree_util.tree_flatten_with_path(params)[0]
        if any(h in jax.tree_util.keystr(p) for h in heads)
    ]  # fmt: skip
    assert changed(pixel_keys(before.params), pixel_keys(after.params)), "the heads learn"

    def count(agent):
        return _convolutions(jax.make_jaxpr(lambda a, b: a.update(b))(agent, batch).jaxpr)

    passes = {f: count(a) for f, a in agents.items()}
    # the test encoder has 3 convolutions; forward passes: 5 with an encoder per network
    # (teacher, student, critic on s; student, target critic on s'), 2 with a shared one
    forward = 3 * (2 if shared else 5)
    assert passes == {False: (11 if shared else 30), True: forward}, passes


@pytest.mark.slow  # ~30 s on 2 CPU cores: three conv encoders to compile, forward and backward
@pytest.mark.parametrize("shared", [False, True])
def test_pixel_observations_update(shared):
    """Dict pixel observations through the whole update: uint8 cameras from the buffer, random
    crop, shared-backbone encoders in teacher, student and critic (or one shared encoder)."""
    batch = pixel_batch()
    assert batch["observations"]["wrist"].dtype == jnp.uint8
    encoder = dataclasses.replace(TINY_ENCODER, shared=shared)
    config = tiny_config(horizon=2, flow_steps=2, encoder=encoder)
    agent = QCFQLAgent.create(jax.random.key(1), batch["observations"], 7, config)
    assert "pixels" in agent.standalone_params("critic")["obs_encoder"]

    @jax.jit
    def update_and_act(agent, batch, key):
        agent, info = agent.update(batch)
        return agent, info, agent.sample_actions(batch["observations"], key)

    agent, info, actions = update_and_act(agent, batch, jax.random.key(2))
    chex.assert_tree_all_finite((agent.params, info))
    assert actions.shape == (4, 14)
    if shared:
        assert float(info["encoder/grad_norm"]) > 0
