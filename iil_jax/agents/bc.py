"""Behaviour-cloning baselines trained on demonstrations only (paper §4.1, "BC").

* :class:`FlowBCAgent`: QC-FQL's flow chunk teacher + distilled student trained by
  :meth:`QCFQLAgent.pretrain` alone (Stage I without ever switching to RL). It acts with the
  teacher by default, since the teacher *is* the behaviour-cloned policy.
* :class:`GaussianBCAgent`: a unimodal Gaussian MLP (MSE on the mean, or Gaussian NLL), the
  classic BC that averages multimodal demonstrations.

Both consume :func:`iil_jax.data.replay.sample_chunks` batches.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from iil_jax.agents.networks import (
    EncoderConfig,
    GaussianPolicy,
    augment_batch,
    check_dims,
    check_positive,
    get_activation,
    make_optimizer,
    masked_mean,
)
from iil_jax.agents.qc_fql import QCFQLAgent, QCFQLConfig

Params = Any
Batch = Mapping[str, Any]


# ----------------------------------------------------------------------------------------------
# Flow BC
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FlowBCConfig:
    """Flow-chunk BC. Network, horizon and flow settings live in ``policy``; its critic fields
    are unused (the critic is allocated but never trained)."""

    policy: QCFQLConfig = dataclasses.field(default_factory=QCFQLConfig)  # shared with QC-FQL
    act_with: str = "teacher"  # "teacher" (Euler flow sample) or "student" (one-step copy)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible field."""
        if self.act_with not in ("teacher", "student"):
            raise ValueError(f"act_with must be 'teacher' or 'student', got {self.act_with!r}")
        self.policy.validate()


class FlowBCAgent(struct.PyTreeNode):
    """Wraps a :class:`QCFQLAgent` whose only update is the behaviour-cloning ``pretrain``."""

    policy: QCFQLAgent
    config: FlowBCConfig = struct.field(pytree_node=False)

    @property
    def step(self) -> jax.Array:
        """Gradient steps taken (the wrapped policy's counter)."""
        return self.policy.step

    @property
    def acting_paths(self) -> tuple[tuple[str, ...], ...]:
        """What `sample_actions` reads: the flow teacher or the one-step student."""
        net = "flow" if self.config.act_with == "teacher" else "actor"
        return (("policy", "params", net),)

    @classmethod
    def create(
        cls,
        key: jax.Array,
        example_obs: Mapping[str, jax.Array],
        act_dim: int,
        config: FlowBCConfig | None = None,
    ) -> FlowBCAgent:
        """Initialise from a *batched* example observation (leaves ``[N, ...]``)."""
        config = FlowBCConfig() if config is None else config
        config.validate()
        return cls(QCFQLAgent.create(key, example_obs, act_dim, config.policy), config)

    def update(self, batch: Batch) -> tuple[FlowBCAgent, dict[str, jax.Array]]:
        """One flow-matching + distillation step (pure, scannable)."""
        policy, info = self.policy.pretrain(batch)
        return self.replace(policy=policy), info

    def sample_actions(self, obs: Any, key: jax.Array) -> jax.Array:
        """obs ``[N, ...]`` -> chunk ``[N, h * act_dim]`` in [-1, 1]."""
        if self.config.act_with == "teacher":
            return self.policy.sample_teacher(obs, key)
        return self.policy.sample_actions(obs, key)


# ----------------------------------------------------------------------------------------------
# Gaussian BC
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GaussianBCConfig:
    """Unimodal Gaussian BC over (optionally chunked) actions."""

    horizon: int = 1  # chunk length predicted at once; 1 = step-wise BC
    hidden_dims: tuple[int, ...] = (512, 512, 512, 512)  # same trunk size as the flow policies
    activation: str = "gelu"  # as QC-FQL's actor
    layer_norm: bool = False  # as QC-FQL's actor
    loss: str = "mse"  # "mse" on tanh(mean) or "nll" (Gaussian NLL with learned std)
    learning_rate: float = 3e-4  # Adam
    grad_clip_norm: float | None = None  # global-norm clipping; None = off
    batch_size: int = 256  # consumed by the trainer's sampler, not by the agent
    log_std_min: float = -5.0  # smooth bounds of the learned log std ("nll" only)
    log_std_max: float = 2.0
    noise_scale: float = 0.0  # acting noise in units of std; 0 = deterministic mean
    augment_pad: int = 4  # pixels only: pad-and-random-crop shift; 0 = off
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)  # pixel encoder

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible field."""
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        check_dims("hidden_dims", self.hidden_dims)
        try:
            get_activation(self.activation)
        except ValueError as err:
            raise ValueError(f"activation: {err}") from None
        if self.loss not in ("mse", "nll"):
            raise ValueError(f"loss must be 'mse' or 'nll', got {self.loss!r}")
        check_positive("learning_rate", self.learning_rate)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError("log_std_min must be < log_std_max")
        if self.noise_scale < 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")
        if self.augment_pad < 0:
            raise ValueError(f"augment_pad must be >= 0, got {self.augment_pad}")
        self.encoder.validate()


def _batch_size(obs: Any) -> int:
    return jax.tree.leaves(obs)[0].shape[0]


class GaussianBCAgent(struct.PyTreeNode):
    """Gaussian MLP BC: ``a ~ N(tanh(m(s)), sigma(s)^2)`` over chunks ``[N, h * act_dim]``."""

    rng: jax.Array
    params: Params
    opt_state: optax.OptState
    step: jax.Array
    config: GaussianBCConfig = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def chunk_dim(self) -> int:
        return self.config.horizon * self.act_dim

    @property
    def net(self) -> GaussianPolicy:
        c = self.config
        return GaussianPolicy(
            self.chunk_dim, c.hidden_dims, c.activation, c.layer_norm, c.log_std_min,
            c.log_std_max, c.encoder,
        )  # fmt: skip

    @property
    def tx(self) -> optax.GradientTransformation:
        return make_optimizer(self.config.learning_rate, self.config.grad_clip_norm)

    @classmethod
    def create(
        cls,
        key: jax.Array,
        example_obs: Mapping[str, jax.Array],
        act_dim: int,
        config: GaussianBCConfig | None = None,
    ) -> GaussianBCAgent:
        """Initialise from a *batched* example observation (leaves ``[N, ...]``)."""
        config = GaussianBCConfig() if config is None else config
        config.validate()
        key_net, key_agent = jax.random.split(key)
        shell = cls(
            rng=key_agent, params={}, opt_state={}, step=jnp.zeros((), jnp.int32),
            config=config, act_dim=int(act_dim),
        )  # fmt: skip
        params = shell.net.init(key_net, example_obs)["params"]
        return shell.replace(params=params, opt_state=shell.tx.init(params))

    def distribution(self, params: Params, obs: Any) -> tuple[jax.Array, jax.Array]:
        """Bounded mean ``tanh(m) [N, D]`` and ``log_std [N, D]``."""
        mean, log_std = self.net.apply({"params": params}, obs)
        return jnp.tanh(mean), log_std

    def loss(self, params: Params, batch: Batch) -> tuple[jax.Array, dict[str, jax.Array]]:
        """MSE or Gaussian NLL per action dimension, masked to valid chunk steps."""
        mean, log_std = self.distribution(params, batch["observations"])
        step_mask = jnp.repeat(batch["valid"], self.act_dim, axis=-1)
        mse = masked_mean(jnp.square(mean - batch["actions"]), step_mask)
        if self.config.loss == "mse":
            loss = mse
        else:
            z = (batch["actions"] - mean) * jnp.exp(-log_std)
            nll = 0.5 * jnp.square(z) + log_std + 0.5 * math.log(2.0 * math.pi)
            loss = masked_mean(nll, step_mask)
        return loss, {"actor/loss": loss, "actor/mse": mse, "actor/log_std": jnp.mean(log_std)}

    def update(self, batch: Batch) -> tuple[GaussianBCAgent, dict[str, jax.Array]]:
        """One BC gradient step (pure, scannable)."""
        rng, key_aug = jax.random.split(self.rng)
        batch = augment_batch(key_aug, batch, self.config.encoder, self.config.augment_pad)
        grads, info = jax.grad(self.loss, has_aux=True)(self.params, batch)
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        info["actor/grad_norm"] = optax.tree.norm(grads)
        agent = self.replace(
            rng=rng, params=optax.apply_updates(self.params, updates), opt_state=opt_state,
            step=self.step + 1,
        )  # fmt: skip
        return agent, info

    def sample_actions(self, obs: Any, key: jax.Array) -> jax.Array:
        """obs ``[N, ...]`` -> chunk ``[N, h * act_dim]``: the mean plus ``noise_scale`` std."""
        mean, log_std = self.distribution(self.params, obs)
        if self.config.noise_scale == 0.0:
            return mean
        eps = jax.random.normal(key, mean.shape)
        return jnp.clip(mean + self.config.noise_scale * jnp.exp(log_std) * eps, -1.0, 1.0)
