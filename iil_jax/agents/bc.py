"""The behaviour-cloning baseline trained on demonstrations only (paper §4.1, "BC").

:class:`FlowBCAgent` is QC-FQL's flow chunk teacher + distilled student trained by
:meth:`QCFQLAgent.pretrain` alone (Stage I without ever switching to RL). It acts with the
teacher by default, since the teacher *is* the behaviour-cloned policy. It consumes
:func:`iil_jax.data.replay.sample_chunks` batches.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
from flax import struct

from iil_jax.agents.networks import (
    EncoderConfig,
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

    # the trainer's view (`agents.base.AgentConfig`): the wrapped policy's
    @property
    def horizon(self) -> int:
        return self.policy.horizon

    @property
    def discount(self) -> float:
        return self.policy.discount

    @property
    def batch_size(self) -> int:
        return self.policy.batch_size

    @property
    def encoder(self) -> EncoderConfig:
        return self.policy.encoder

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
        encoder = (("policy", "params", "encoder"),) if self.policy.shared else ()
        return (("policy", "params", net), *encoder)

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

    def with_pretrained_encoder(self) -> FlowBCAgent:
        """The policy's encoders set to ``config.policy.encoder.init_from``'s weights."""
        return self.replace(policy=self.policy.with_pretrained_encoder())

    def pretrain(self, batch: Batch) -> tuple[FlowBCAgent, dict[str, jax.Array]]:
        """One flow-matching + distillation step (pure, scannable)."""
        policy, info = self.policy.pretrain(batch)
        return self.replace(policy=policy), info

    def update(
        self, batch: Batch, critic_only: bool = False
    ) -> tuple[FlowBCAgent, dict[str, jax.Array]]:
        """BC knows one update, its pretraining step; the critic is never trained."""
        if critic_only:
            raise ValueError("flow BC has no critic to warm up")
        return self.pretrain(batch)

    def sample_actions(self, obs: Any, key: jax.Array) -> jax.Array:
        """obs ``[N, ...]`` -> chunk ``[N, h * act_dim]`` in [-1, 1]."""
        if self.config.act_with == "teacher":
            return self.policy.sample_teacher(obs, key)
        return self.policy.sample_actions(obs, key)
