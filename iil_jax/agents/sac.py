"""SAC as used by HIL-SERL (the paper's baseline): tanh-Gaussian actor, h = 1, critic ensemble
with a min target, learned temperature, LayerNorm-tanh MLPs.

Suction command ``g`` (last action dimension). HIL-SERL trains a separate discrete "grasp
critic" (DQN over close / stay / open) for the gripper. We keep the simpler choice of treating
``g`` as one more continuous tanh-Gaussian dimension in [-1, 1]; the environment engages suction
for ``g > 0`` and releases it otherwise (the same threshold the QC-FQL chunks go through), so
both methods see the identical action space and no extra network or replay field is needed.
The target entropy ``-|A| / 2`` counts ``g`` as a full dimension.

The batch format is :func:`iil_jax.data.replay.sample_chunks` with ``horizon = 1``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import struct

from iil_jax.agents.base import ActorCritic
from iil_jax.agents.networks import (
    Critic,
    EncoderConfig,
    GaussianPolicy,
    augment_batch,
    check_dims,
    check_positive,
    critic_weight,
    discounted_returns,
    get_activation,
    masked_mean,
    polyak,
)

Params = Any
Batch = Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """HIL-SERL SAC hyper-parameters (defaults from HIL-SERL's ``SACAgent.create_pixels``)."""

    hidden_dims: tuple[int, ...] = (256, 256)  # actor and each critic head (HIL-SERL)
    activation: str = "tanh"  # HIL-SERL uses tanh with LayerNorm
    layer_norm: bool = True  # LayerNorm in every hidden layer, actor and critic
    num_critics: int = 2  # ensemble size; the target takes the min over it
    critic_agg: str = "min"  # target aggregation: "min" (clipped double Q) or "mean"
    learning_rate: float = 3e-4  # Adam for actor, critic and temperature
    grad_clip_norm: float | None = None  # global-norm clipping per network; None = off
    batch_size: int = 256  # consumed by the trainer's sampler, not by the agent
    discount: float = 0.99  # gamma, the one discount used everywhere
    tau: float = 0.005  # Polyak rate of the target critic
    critic_actor_ratio: int = 1  # critic steps per actor and temperature step (HIL-SERL: 2);
    # the actor steps on every `critic_actor_ratio`-th update, after the critic-only ones
    init_temperature: float = 1e-2  # initial entropy temperature (HIL-SERL)
    target_entropy: float | None = None  # None -> -act_dim / 2 (HIL-SERL)
    backup_entropy: bool = False  # subtract alpha * log pi in the TD target (HIL-SERL: off)
    log_std_min: float = -10.0  # smooth bounds of the actor's log standard deviation
    log_std_max: float = 2.0
    augment_pad: int = 4  # pixels only: pad-and-random-crop shift; 0 = off
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)  # pixel encoder
    horizon: ClassVar[int] = 1  # one action per step: HIL-SERL's SAC does not chunk

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible field."""
        check_dims("hidden_dims", self.hidden_dims)
        try:
            get_activation(self.activation)
        except ValueError as err:
            raise ValueError(f"activation: {err}") from None
        if self.num_critics < 1:
            raise ValueError(f"num_critics must be >= 1, got {self.num_critics}")
        if self.critic_agg not in ("min", "mean"):
            raise ValueError(f"critic_agg must be 'min' or 'mean', got {self.critic_agg!r}")
        check_positive("learning_rate", self.learning_rate)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.critic_actor_ratio < 1:
            raise ValueError(f"critic_actor_ratio must be >= 1, got {self.critic_actor_ratio}")
        check_positive("init_temperature", self.init_temperature)
        if self.log_std_min >= self.log_std_max:
            raise ValueError("log_std_min must be < log_std_max")
        if self.augment_pad < 0:
            raise ValueError(f"augment_pad must be >= 0, got {self.augment_pad}")
        self.encoder.validate()
        if self.encoder.shared:
            raise ValueError("encoder.shared: SAC keeps an encoder per network (QC-FQL only)")


def tanh_gaussian_sample(
    key: jax.Array, mean: jax.Array, log_std: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised ``a = tanh(mean + std * eps)`` and its log-density ``[N]``.

    ``log pi(a) = sum_d [log N(u_d; mean, std) - log(1 - tanh(u_d)^2)]`` with the Jacobian term
    written as ``2 (log 2 - u - softplus(-2u))``, which is exact and never takes ``log(0)``.
    """
    eps = jax.random.normal(key, mean.shape)
    u = mean + jnp.exp(log_std) * eps
    gauss = -0.5 * jnp.square(eps) - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gauss - log_det, axis=-1)


def _batch_size(obs: Any) -> int:
    return jax.tree.leaves(obs)[0].shape[0]


class SACAgent(ActorCritic):
    """SAC learner state. ``params`` holds ``{'actor', 'critic', 'temperature'}``."""

    config: SACConfig = struct.field(pytree_node=False)

    @property
    def actor_net(self) -> GaussianPolicy:
        c = self.config
        return GaussianPolicy(
            self.act_dim, c.hidden_dims, c.activation, c.layer_norm, c.log_std_min,
            c.log_std_max, c.encoder,
        )  # fmt: skip

    @property
    def critic_net(self) -> Critic:
        c = self.config
        return Critic(c.hidden_dims, c.num_critics, c.activation, c.layer_norm, c.encoder)

    @property
    def target_entropy(self) -> float:
        c = self.config
        return -self.act_dim / 2.0 if c.target_entropy is None else float(c.target_entropy)

    @classmethod
    def create(
        cls,
        key: jax.Array,
        example_obs: Mapping[str, jax.Array],
        act_dim: int,
        config: SACConfig | None = None,
    ) -> SACAgent:
        """Initialise parameters from a *batched* example observation (leaves ``[N, ...]``)."""
        config = SACConfig() if config is None else config
        config.validate()
        key_actor, key_critic, key_agent = jax.random.split(key, 3)
        shell = cls(
            rng=key_agent, params={}, target_critic={}, opt_state={},
            step=jnp.zeros((), jnp.int32), config=config, act_dim=int(act_dim),
        )  # fmt: skip

        actions = jnp.zeros((_batch_size(example_obs), act_dim), jnp.float32)
        params = {
            "actor": shell.actor_net.init(key_actor, example_obs)["params"],
            "critic": shell.critic_net.init(key_critic, example_obs, actions)["params"],
            # Explicit float32: a weakly-typed scalar would change type after the first update
            # and force a retrace.
            "temperature": {
                "log_alpha": jnp.log(jnp.asarray(config.init_temperature, jnp.float32))
            },
        }
        opt_state = {name: shell.tx.init(p) for name, p in params.items()}
        return shell.replace(params=params, target_critic=params["critic"], opt_state=opt_state)

    # ------------------------------------------------------------------------------ sampling
    def policy(self, actor_params: Params, obs: Any, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Sampled actions ``[N, A]`` in (-1, 1) and their log-probabilities ``[N]``."""
        mean, log_std = self.actor_net.apply({"params": actor_params}, obs)
        return tanh_gaussian_sample(key, mean, log_std)

    def sample_actions(self, obs: Any, key: jax.Array, deterministic: bool = False) -> jax.Array:
        """obs ``[N, ...]`` -> actions ``[N, A]``; ``deterministic`` returns ``tanh(mean)``."""
        if deterministic:
            mean, _ = self.actor_net.apply({"params": self.params["actor"]}, obs)
            return jnp.tanh(mean)
        return self.policy(self.params["actor"], obs, key)[0]

    # ------------------------------------------------------------------------------ losses
    def critic_target(
        self,
        target_critic: Params,
        batch: Batch,
        next_actions: jax.Array,
        next_logp: jax.Array,
        alpha: jax.Array,
    ) -> tuple[jax.Array, jax.Array]:
        """One-step target ``r + gamma (1 - terminated) [agg_i Qbar_i(s', a') - alpha log pi]``
        (entropy term only with ``backup_entropy``) and the loss weight, both ``[N]``."""
        c = self.config
        next_qs = self.critic_net.apply(
            {"params": target_critic}, batch["next_observations"], next_actions
        )
        next_q = next_qs.min(axis=0) if c.critic_agg == "min" else next_qs.mean(axis=0)
        if c.backup_entropy:
            next_q = next_q - alpha * next_logp
        target = discounted_returns(batch, c.discount) + c.discount * batch["masks"][:, -1] * next_q
        return jax.lax.stop_gradient(target), critic_weight(batch)

    def loss_terms(
        self, params: dict[str, Params], batch: Batch, key: jax.Array
    ) -> tuple[dict[str, jax.Array], dict[str, jax.Array]]:
        """Scalar terms ``critic``, ``actor``, ``temperature`` (sum = total loss) and metrics.

        The TD target uses ``stop_gradient`` actor/temperature and the target critic; the
        actor loss uses ``stop_gradient`` critic and temperature; the temperature loss a
        ``stop_gradient`` entropy.
        """
        if batch["actions"].shape[-1] != self.act_dim:
            raise ValueError(
                f"SAC is step-wise (h = 1): expected actions [N, {self.act_dim}], "
                f"got {batch['actions'].shape}; sample the buffer with horizon=1"
            )
        sg = jax.lax.stop_gradient
        key_next, key_actor = jax.random.split(key)
        obs = batch["observations"]
        start_weight = batch["valid"][:, 0]
        alpha = jnp.exp(params["temperature"]["log_alpha"])

        next_actions, next_logp = self.policy(
            sg(params["actor"]), batch["next_observations"], key_next
        )
        target, weight = self.critic_target(
            self.target_critic, batch, next_actions, next_logp, sg(alpha)
        )
        # One critic encoder pass: with gradient for the TD loss, frozen for the actor's -Q.
        critic = self.critic_net
        features = critic.apply({"params": params["critic"]}, obs, method="encode")
        q_data = critic.apply(
            {"params": params["critic"]}, features, batch["actions"], method="heads"
        )
        critic_loss = masked_mean(jnp.square(q_data - target[None]), weight[None])

        actions, logp = self.policy(params["actor"], obs, key_actor)
        q_pi = critic.apply(
            {"params": sg(params["critic"])}, sg(features), actions, method="heads"
        ).mean(axis=0)
        actor_loss = masked_mean(sg(alpha) * logp - q_pi, start_weight)

        entropy = -masked_mean(logp, start_weight)
        temperature_loss = alpha * sg(entropy - self.target_entropy)

        terms = {"critic": critic_loss, "actor": actor_loss, "temperature": temperature_loss}
        info = {
            "critic/loss": critic_loss,
            "critic/q_mean": masked_mean(q_data.mean(0), weight),
            "critic/q_max": jnp.max(q_data),
            "critic/q_min": jnp.min(q_data),
            "critic/target_mean": masked_mean(target, weight),
            "critic/weight_mean": jnp.mean(weight),
            "actor/loss": actor_loss,
            "actor/q_mean": masked_mean(q_pi, start_weight),
            "actor/entropy": entropy,
            "actor/temperature": alpha,
            "actor/temperature_loss": temperature_loss,
        }
        return terms, info

    def update(
        self, batch: Batch, critic_only: bool = False
    ) -> tuple[SACAgent, dict[str, jax.Array]]:
        """One gradient step on the critic, and on actor and temperature on every
        ``critic_actor_ratio``-th call (HIL-SERL's critic-to-actor ratio); Polyak the target.

        Pure and scannable. ``critic_only`` (static) steps the critic alone, actor and
        temperature frozen (a critic warm-up).
        """
        rng, key_aug, key_loss = jax.random.split(self.rng, 3)
        batch = augment_batch(key_aug, batch, self.config.encoder, self.config.augment_pad)

        def total_loss(params: dict[str, Params]) -> tuple[jax.Array, dict[str, jax.Array]]:
            terms, info = self.loss_terms(params, batch, key_loss)
            return terms["critic"] + terms["actor"] + terms["temperature"], info

        grads, info = jax.grad(total_loss, has_aux=True)(self.params)
        params, opt_state = dict(self.params), dict(self.opt_state)
        ratio = self.config.critic_actor_ratio
        actor_turn = (self.step % ratio) == ratio - 1  # traced: True on every step for ratio 1
        for name in ("critic",) if critic_only else ("critic", "actor", "temperature"):
            updates, stepped = self.tx.update(grads[name], opt_state[name], params[name])
            new = optax.apply_updates(params[name], updates)
            if name != "critic" and ratio > 1:  # keep the old actor and its optimiser state
                new, stepped = jax.tree.map(
                    lambda a, b: jnp.where(actor_turn, a, b),
                    (new, stepped),
                    (params[name], opt_state[name]),
                )
            params[name], opt_state[name] = new, stepped
        info["critic/grad_norm"] = optax.tree.norm(grads["critic"])
        info["actor/grad_norm"] = optax.tree.norm(grads["actor"])
        target = polyak(self.target_critic, params["critic"], self.config.tau)
        agent = self.replace(
            rng=rng, params=params, target_critic=target, opt_state=opt_state, step=self.step + 1
        )
        return agent, info
