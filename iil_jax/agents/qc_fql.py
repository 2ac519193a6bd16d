"""QC-FQL: flow Q-learning over action chunks (paper §3.3; Li et al. "Q-chunking", Park et al. FQL).

Three networks over flattened chunks ``a_{t:t+h}`` of size ``D = h * act_dim``:

* teacher ``v(s, x_t, t)``: flow-matching velocity field, trained by behaviour cloning on the
  buffer's chunks and sampled by Euler integration from ``x_0 ~ N(0, I)``;
* student ``mu(s, z)``: one-step policy that maximises the critic while staying close to the
  teacher's sample for the same noise ``z`` (the distillation term of paper eq. 1);
* critic ensemble ``Q_i(s, a_{t:t+h})`` with the chunked TD target
  ``sum_{k<h} gamma^k r_{t+k} + gamma^h (1 - terminated) agg_i Qbar_i(s_{t+h}, mu(s_{t+h}, z'))``.

``h = 1`` is the paper's "Flow (1-step TD)" ablation with identical code.

The batch format is the one returned by :func:`iil_jax.data.replay.sample_chunks`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from iil_jax.agents.base import ActorCritic
from iil_jax.agents.networks import (
    COMPUTE_DTYPES,
    Critic,
    EncoderConfig,
    FlowField,
    ObsEncoder,
    OneStepPolicy,
    augment_batch,
    check_dims,
    check_positive,
    critic_weight,
    discounted_returns,
    get_activation,
    has_images,
    masked_mean,
    polyak,
)

Params = Any
Batch = Mapping[str, Any]

# With a shared encoder the three networks are heads over its features, passed to them as this
# one observation key (their own encoders then read it as they read a state vector).
FEATURES = "features"


@dataclasses.dataclass(frozen=True)
class QCFQLConfig:
    """QC-FQL hyper-parameters. Defaults follow FQL / QC unless the paper says otherwise."""

    horizon: int = 10  # h: chunk length; paper uses 10 (1.0 s at 10 Hz); 1 = "Flow (1-step TD)"
    flow_steps: int = 10  # Euler steps of the teacher sampler (FQL / QC use 10)
    # Unroll the Euler loop of the update's teacher sample; None: on accelerators only. On an
    # H100 unrolled updates ran 1.13-1.15x as fast; on 2 CPU cores 0.93-0.98x (no gain).
    unroll_flow: bool | None = None
    actor_hidden_dims: tuple[int, ...] = (512, 512, 512, 512)  # teacher and student MLPs
    critic_hidden_dims: tuple[int, ...] = (512, 512, 512, 512)  # each critic head
    activation: str = "gelu"  # FQL's MLP activation
    actor_layer_norm: bool = False  # FQL leaves actor MLPs un-normalised
    critic_layer_norm: bool = True  # LayerNorm critics avoid Q divergence under high UTD
    # Compute dtype of the MLPs' hidden layers, over float32 parameters (LayerNorm and output
    # layers stay float32; checkpoints and exports unchanged). "bfloat16" is meant for GPUs'
    # tensor cores (its speed there is not yet measured); on 2 CPU cores it halved the rate.
    mlp_dtype: str = "float32"
    num_critics: int = 2  # critic ensemble size
    q_agg: str = "mean"  # target aggregation over the ensemble: "mean" (QC/FQL) or "min"
    learning_rate: float = 3e-4  # Adam, shared by all three networks
    grad_clip_norm: float | None = None  # global-norm clipping per network; None = off (as FQL)
    batch_size: int = 256  # consumed by the trainer's sampler, not by the agent
    discount: float = 0.99  # gamma: used for the chunk return and for gamma^h; the only one
    tau: float = 0.005  # Polyak rate of the target critic
    # Distillation weight alpha (eq. 1, on a per-dimension mean squared error as in FQL).
    # QC uses 100 for h = 5 on OGBench. Not tuned for h = 10 here: Table 2's sweep varies the
    # updates per epoch only (experiments/table2.py), and the full method seats 99.5% at 100.
    alpha: float = 100.0
    normalize_q_loss: bool = False  # scale -Q by stop_grad(1 / mean|Q|) (FQL option)
    augment_pad: int = 4  # pixels only: pad-and-random-crop shift (DrQ / HIL-SERL); 0 = off
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)  # pixel encoder

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible field."""
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {self.flow_steps}")
        check_dims("actor_hidden_dims", self.actor_hidden_dims)
        check_dims("critic_hidden_dims", self.critic_hidden_dims)
        try:
            get_activation(self.activation)
        except ValueError as err:
            raise ValueError(f"activation: {err}") from None
        if self.num_critics < 1:
            raise ValueError(f"num_critics must be >= 1, got {self.num_critics}")
        if self.q_agg not in ("mean", "min"):
            raise ValueError(f"q_agg must be 'mean' or 'min', got {self.q_agg!r}")
        if self.mlp_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"mlp_dtype must be one of {sorted(COMPUTE_DTYPES)}, got {self.mlp_dtype!r}"
            )
        check_positive("learning_rate", self.learning_rate)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        if self.augment_pad < 0:
            raise ValueError(f"augment_pad must be >= 0, got {self.augment_pad}")
        self.encoder.validate()


def _batch_size(obs: Any) -> int:
    return jax.tree.leaves(obs)[0].shape[0]


class QCFQLAgent(ActorCritic):
    """QC-FQL learner state. ``params`` holds ``{'flow', 'actor', 'critic'}``; the student
    (``actor``) is what acts."""

    config: QCFQLConfig = struct.field(pytree_node=False)

    # ------------------------------------------------------------------------------ networks
    @property
    def chunk_dim(self) -> int:
        """``D = horizon * act_dim``: size of a flattened action chunk."""
        return self.config.horizon * self.act_dim

    @property
    def shared(self) -> bool:
        """Whether one encoder (``params['encoder']``) feeds teacher, student and critic."""
        return self.config.encoder.shared

    def networks(self, heads: bool = False) -> tuple[FlowField, OneStepPolicy, Critic]:
        """Teacher, student and critic. Stand-alone (each reading observations through its own
        encoder) unless ``heads``: then each reads ``{FEATURES: float[N, F]}``."""
        c, enc = self.config, self.config.encoder
        if heads:
            enc = dataclasses.replace(enc, state_key=FEATURES, shared=False)
        return (
            FlowField(
                self.chunk_dim, c.actor_hidden_dims, c.activation, c.actor_layer_norm, enc,
                c.mlp_dtype,
            ),
            OneStepPolicy(
                self.chunk_dim, c.actor_hidden_dims, c.activation, c.actor_layer_norm, enc,
                c.mlp_dtype,
            ),
            Critic(
                c.critic_hidden_dims, c.num_critics, c.activation, c.critic_layer_norm, enc,
                c.mlp_dtype,
            ),
        )  # fmt: skip

    @property
    def flow_net(self) -> FlowField:
        """The teacher as a stand-alone network (see :meth:`standalone_params`)."""
        return self.networks()[0]

    @property
    def actor_net(self) -> OneStepPolicy:
        """The student as a stand-alone network: what acts and what is exported."""
        return self.networks()[1]

    @property
    def critic_net(self) -> Critic:
        return self.networks()[2]

    @property
    def encoder_net(self) -> ObsEncoder:
        """The shared encoder: observation -> ``float32[N, F]``."""
        return ObsEncoder(self.config.encoder)

    @property
    def acting_paths(self) -> tuple[tuple[str, ...], ...]:
        """What `sample_actions` reads: the student, and the shared encoder if there is one."""
        return (("params", "actor"),) + ((("params", "encoder"),) if self.shared else ())

    @property
    def encoder_paths(self) -> tuple[tuple[str, ...], ...]:
        if self.shared:
            return (("params", "encoder"),)
        nets = [("params", name, "obs_encoder") for name in ("flow", "actor", "critic")]
        return (*nets, ("target_critic", "obs_encoder"))

    def standalone_params(self, name: str) -> Params:
        """Parameters of network ``name`` (``'flow'``, ``'actor'``, ``'critic'``) as its
        stand-alone form reads them: with a shared encoder, that encoder's parameters sit where
        the network's own encoder's would, so acting and export are the same either way."""
        if not self.shared:
            return self.params[name]
        return {**self.params[name], "obs_encoder": self.params["encoder"]}

    @classmethod
    def create(
        cls,
        key: jax.Array,
        example_obs: Mapping[str, jax.Array],
        act_dim: int,
        config: QCFQLConfig | None = None,
    ) -> QCFQLAgent:
        """Initialise parameters from a *batched* example observation (leaves ``[N, ...]``)."""
        config = QCFQLConfig() if config is None else config
        config.validate()
        if config.encoder.shared and not has_images(example_obs, config.encoder):
            raise ValueError(
                "agent.encoder.shared needs pixel observations: a state vector has no encoder"
            )
        key_flow, key_actor, key_critic, key_agent = jax.random.split(key, 4)
        shell = cls(
            rng=key_agent, params={}, target_critic={}, opt_state={},
            step=jnp.zeros((), jnp.int32), config=config, act_dim=int(act_dim),
        )  # fmt: skip
        n = _batch_size(example_obs)
        x = jnp.zeros((n, shell.chunk_dim), jnp.float32)
        t = jnp.zeros((n, 1), jnp.float32)
        params, inputs = {}, example_obs
        if config.encoder.shared:
            key_agent, key_encoder = jax.random.split(key_agent)
            shell = shell.replace(rng=key_agent)
            params["encoder"] = shell.encoder_net.init(key_encoder, example_obs)["params"]
            features = jax.eval_shape(shell.encoder_net.apply, {"params": params["encoder"]},
                                      example_obs)  # fmt: skip
            inputs = {FEATURES: jnp.zeros(features.shape, features.dtype)}
        flow_net, actor_net, critic_net = shell.networks(heads=config.encoder.shared)
        params.update({
            "flow": flow_net.init(key_flow, inputs, x, t)["params"],
            "actor": actor_net.init(key_actor, inputs, x)["params"],
            "critic": critic_net.init(key_critic, inputs, x)["params"],
        })  # fmt: skip
        opt_state = {name: shell.tx.init(p) for name, p in params.items()}
        return shell.replace(params=params, target_critic=params["critic"], opt_state=opt_state)

    # ------------------------------------------------------------------------------ sampling
    def euler_sample(self, flow_params: Params, obs: Any, noise: jax.Array) -> jax.Array:
        """Integrate the teacher from ``noise [N, D]`` at t=0 to t=1 in ``flow_steps`` Euler
        steps (t_i = i / steps) and clip to [-1, 1] -> ``[N, D]``."""
        # Observation features once, not once per Euler step (matters for the ResNet).
        features = self.flow_net.apply({"params": flow_params}, obs, method=FlowField.encode)
        return self.integrate(flow_params, features, noise)

    def integrate(self, flow_params: Params, features: jax.Array, noise: jax.Array) -> jax.Array:
        """:meth:`euler_sample` from precomputed observation features ``[N, F]``."""
        net, steps, variables = self.flow_net, self.config.flow_steps, {"params": flow_params}
        unroll = self.config.unroll_flow
        unroll = jax.default_backend() != "cpu" if unroll is None else unroll

        def body(i: jax.Array, x: jax.Array) -> jax.Array:
            t = jnp.full((x.shape[0], 1), i.astype(jnp.float32) / steps)
            v = net.apply(variables, features, x, t, method=FlowField.velocity)
            return x + v / steps

        return jnp.clip(jax.lax.fori_loop(0, steps, body, noise, unroll=unroll), -1.0, 1.0)

    def sample_actions(self, obs: Any, key: jax.Array) -> jax.Array:
        """Student chunk ``clip(mu(s, z))``, ``z ~ N(0, I)``: obs ``[N, ...]`` -> ``[N, D]``."""
        z = jax.random.normal(key, (_batch_size(obs), self.chunk_dim))
        params = self.standalone_params("actor")
        return jnp.clip(self.actor_net.apply({"params": params}, obs, z), -1, 1)

    def sample_teacher(self, obs: Any, key: jax.Array) -> jax.Array:
        """Teacher chunk by Euler integration: obs ``[N, ...]`` -> ``[N, D]`` in [-1, 1]."""
        noise = jax.random.normal(key, (_batch_size(obs), self.chunk_dim))
        return self.euler_sample(self.standalone_params("flow"), obs, noise)

    # ------------------------------------------------------------------------------ losses
    def critic_target(
        self,
        target_critic: Params,
        batch: Batch,
        next_actions: jax.Array,
        next_features: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Chunked TD target and per-sample loss weight, both ``[N]``.

        ``y = sum_{k<h} gamma^k r_{t+k} valid_k + gamma^h masks[-1] agg_i Qbar_i(s', a')``;
        ``weight = valid[-1] * next_valid`` drops chunks whose episode ends before their last
        step (a success *at* the last step is kept and does not bootstrap; a time-out there
        bootstraps from the stored final observation). With a shared encoder the target heads
        read ``next_features``, its encoding of ``s'`` (DrQ-v2 keeps no target encoder).
        """
        c = self.config
        if next_features is None:
            critic, next_in = self.critic_net, batch["next_observations"]
        else:
            critic, next_in = self.networks(heads=True)[2], {FEATURES: next_features}
        next_qs = critic.apply({"params": target_critic}, next_in, next_actions)
        next_q = next_qs.mean(axis=0) if c.q_agg == "mean" else next_qs.min(axis=0)
        bootstrap = batch["masks"][:, -1]
        target = discounted_returns(batch, c.discount) + c.discount**c.horizon * bootstrap * next_q
        return jax.lax.stop_gradient(target), critic_weight(batch)

    def flow_loss(
        self, flow_params: Params, batch: Batch, key: jax.Array, features: jax.Array | None = None
    ) -> jax.Array:
        """Conditional flow matching on the data chunk ``x_1``, masked per valid step.

        ``features`` (the teacher's encoding of ``batch['observations']``) may be passed to
        share one encoder pass with the distillation target.
        """
        chunk, net = batch["actions"], self.flow_net
        if features is None:  # a stand-alone teacher
            features = net.apply({"params": flow_params}, batch["observations"], method="encode")
        key_noise, key_time = jax.random.split(key)
        x0 = jax.random.normal(key_noise, chunk.shape)
        t = jax.random.uniform(key_time, (chunk.shape[0], 1))
        x_t = (1.0 - t) * x0 + t * chunk
        v = net.apply({"params": flow_params}, features, x_t, t, method=FlowField.velocity)
        # Steps after the episode's end belong to another episode: never imitate them.
        step_mask = jnp.repeat(batch["valid"], self.act_dim, axis=-1)
        return masked_mean(jnp.square(v - (chunk - x0)), step_mask)

    def loss_terms(
        self, params: dict[str, Params], batch: Batch, key: jax.Array, with_critic: bool = True
    ) -> tuple[dict[str, jax.Array], dict[str, jax.Array]]:
        """All loss terms as scalars, plus metrics. ``total = critic + flow + actor`` where
        ``actor = q + alpha * distill``. Gradients are isolated by construction:

        * the TD target uses ``stop_gradient`` actor params and target-critic params;
        * the actor's ``-Q`` uses ``stop_gradient`` critic params;
        * the distillation target is a ``stop_gradient`` teacher sample.
        """
        c = self.config
        if batch["actions"].shape[-1] != self.chunk_dim or batch["valid"].shape[-1] != c.horizon:
            raise ValueError(
                f"batch chunks do not match horizon={c.horizon}, act_dim={self.act_dim}: "
                f"actions {batch['actions'].shape}, valid {batch['valid'].shape}; sample the "
                f"buffer with the agent's horizon"
            )
        key_flow, key_distill, key_next = jax.random.split(key, 3)
        obs, sg = batch["observations"], jax.lax.stop_gradient
        start_weight = batch["valid"][:, 0]  # 0 only for rows drawn from an empty buffer
        n, dim = batch["actions"].shape
        terms: dict[str, jax.Array] = {}
        info: dict[str, jax.Array] = {}

        # Each network's input: the observation, read by its own encoder; or, with a shared
        # encoder, that encoder's features of it (one pass, trained by the flow and TD losses;
        # the student reads them without gradient).
        flow_net, actor_net, critic = self.networks(heads=self.shared)
        if self.shared:
            features = self.encoder_net.apply({"params": params["encoder"]}, obs)
            flow_in, actor_in, critic_in = (
                {FEATURES: f} for f in (features, sg(features), features)
            )
        else:
            flow_in = actor_in = critic_in = obs

        # One teacher encoder pass serves the flow loss and (without gradient) the teacher target.
        flow_features = flow_net.apply({"params": params["flow"]}, flow_in, method="encode")
        terms["flow"] = self.flow_loss(params["flow"], batch, key_flow, flow_features)

        # Student: same noise into teacher (target, no gradient) and student.
        z = jax.random.normal(key_distill, (n, dim))
        teacher = sg(self.integrate(sg(params["flow"]), sg(flow_features), z))
        student = actor_net.apply({"params": params["actor"]}, actor_in, z)
        terms["distill"] = masked_mean(jnp.mean(jnp.square(student - teacher), -1), start_weight)
        data_mse = masked_mean(
            jnp.square(jnp.clip(student, -1, 1) - batch["actions"]),
            jnp.repeat(batch["valid"], self.act_dim, axis=-1),
        )
        info["actor/flow_loss"] = terms["flow"]
        info["actor/distill_loss"] = terms["distill"]
        info["actor/data_mse"] = data_mse

        if not with_critic:
            return terms, info

        # One critic encoder pass: with gradient for the TD loss, frozen for the actor's -Q.
        critic_features = critic.apply({"params": params["critic"]}, critic_in, method="encode")
        qs = critic.apply(
            {"params": sg(params["critic"])},
            sg(critic_features),
            jnp.clip(student, -1.0, 1.0),
            method="heads",
        )
        q = qs.mean(axis=0)
        q_loss = -masked_mean(q, start_weight)
        q_scale = jnp.ones(())
        if c.normalize_q_loss:
            q_scale = sg(1.0 / jnp.maximum(masked_mean(jnp.abs(q), start_weight), 1e-6))
        terms["q"] = q_scale * q_loss
        terms["actor"] = terms["q"] + c.alpha * terms["distill"]

        # Critic: next chunk from the current student, without gradient into the student.
        next_obs, next_features = batch["next_observations"], None
        if self.shared:  # one more pass of the shared encoder, without gradient
            next_features = sg(self.encoder_net.apply({"params": params["encoder"]}, next_obs))
            next_obs = {FEATURES: next_features}
        z_next = jax.random.normal(key_next, (n, dim))
        next_actions = jnp.clip(
            actor_net.apply({"params": sg(params["actor"])}, next_obs, z_next), -1.0, 1.0
        )
        target, weight = self.critic_target(self.target_critic, batch, next_actions, next_features)
        q_data = critic.apply(
            {"params": params["critic"]}, critic_features, batch["actions"], method="heads"
        )
        terms["critic"] = masked_mean(jnp.square(q_data - target[None]), weight[None])

        info.update({
            "actor/loss": terms["actor"],
            "actor/q_loss": terms["q"],
            "actor/q_mean": masked_mean(q, start_weight),
            "actor/q_scale": q_scale,
            "critic/loss": terms["critic"],
            "critic/q_mean": masked_mean(q_data.mean(0), weight),
            "critic/q_max": jnp.max(q_data),
            "critic/q_min": jnp.min(q_data),
            "critic/target_mean": masked_mean(target, weight),
            "critic/weight_mean": jnp.mean(weight),
        })  # fmt: skip
        return terms, info

    # ------------------------------------------------------------------------------ updates
    def update(
        self, batch: Batch, critic_only: bool = False
    ) -> tuple[QCFQLAgent, dict[str, jax.Array]]:
        """One gradient step on critic, teacher and student, then Polyak the target critic.

        Pure and scannable: ``lax.scan(lambda a, b: a.update(b), agent, batches)``.
        ``critic_only`` (static) steps the critic alone, the policy frozen (a critic warm-up).
        """
        rng, key_aug, key_loss = jax.random.split(self.rng, 3)
        batch = augment_batch(key_aug, batch, self.config.encoder, self.config.augment_pad)

        def total_loss(params: dict[str, Params]) -> tuple[jax.Array, dict[str, jax.Array]]:
            terms, info = self.loss_terms(params, batch, key_loss)
            return terms["critic"] + terms["flow"] + terms["actor"], info

        grads, info = jax.grad(total_loss, has_aux=True)(self.params)
        names = ("critic",) if critic_only else ("critic", "flow", "actor")
        if self.shared and not critic_only:  # the warm-up keeps the student's input as it is
            names += ("encoder",)
        params, opt_state = self.apply_gradients(grads, names)
        info["critic/grad_norm"] = optax.tree.norm(grads["critic"])
        info["actor/grad_norm"] = optax.tree.norm(grads["actor"])
        info["actor/flow_grad_norm"] = optax.tree.norm(grads["flow"])
        if self.shared:
            info["encoder/grad_norm"] = optax.tree.norm(grads["encoder"])
        target = polyak(self.target_critic, params["critic"], self.config.tau)
        agent = self.replace(
            rng=rng, params=params, target_critic=target, opt_state=opt_state, step=self.step + 1
        )
        return agent, info

    def pretrain(self, batch: Batch) -> tuple[QCFQLAgent, dict[str, jax.Array]]:
        """Stage I behaviour cloning: teacher flow matching + student distillation, no critic.

        The critic, its target and its optimiser state are left untouched.
        """
        rng, key_aug, key_loss = jax.random.split(self.rng, 3)
        batch = augment_batch(key_aug, batch, self.config.encoder, self.config.augment_pad)

        def bc_loss(policy: dict[str, Params]) -> tuple[jax.Array, dict[str, jax.Array]]:
            terms, info = self.loss_terms(
                {**self.params, **policy}, batch, key_loss, with_critic=False
            )
            return terms["flow"] + terms["distill"], info

        names = ("flow", "actor") + (("encoder",) if self.shared else ())
        policy = {name: self.params[name] for name in names}
        grads, info = jax.grad(bc_loss, has_aux=True)(policy)
        params, opt_state = self.apply_gradients(grads, names)
        info["actor/loss"] = info["actor/flow_loss"] + info["actor/distill_loss"]
        info["actor/grad_norm"] = optax.tree.norm(grads["actor"])
        info["actor/flow_grad_norm"] = optax.tree.norm(grads["flow"])
        if self.shared:
            info["encoder/grad_norm"] = optax.tree.norm(grads["encoder"])
        agent = self.replace(rng=rng, params=params, opt_state=opt_state, step=self.step + 1)
        return agent, info
