"""What the trainer needs of an agent, and the state that QC-FQL and SAC share.

An agent is one ``flax.struct.PyTreeNode``; the trainer (`iil_jax.training.phases`) uses only:

    Agent.create(key, example_obs, act_dim, config)   example_obs: a *batched* observation
    agent.pretrain(batch) -> (agent, info)            Stage I, on demonstration chunks
    agent.update(batch, critic_only=False)            Stages II/III, on 50/50 batches
    agent.sample_actions(obs, key) -> [N, h * A]      a chunk per world
    agent.step                                        gradient steps taken (int32)
    agent.acting_paths                                what `sample_actions` reads (policies)

and of its config, ``horizon`` (steps per chunk), ``discount`` and ``batch_size``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

import jax
import optax
from flax import struct

from iil_jax.agents.networks import load_encoder, make_optimizer, with_encoder

Params = Any
Batch = Mapping[str, Any]

# How the programs that run agents' updates are compiled (`jax.jit(..., compiler_options=)`).
# XLA:GPU records a program's kernels into CUDA graphs and by default (``LHS``) chains them in
# its latency-hiding schedule's order, one after another. An update is many small kernels with
# independent branches (the critic ensemble, the actor, the teacher's Euler steps); scheduled
# by their data dependencies instead, QC-FQL's state update at batch 256 ran 1.64x as fast in
# float32 and 1.85x with bf16 MLPs on an H200 (experiments/RESULTS.md). Other backends ignore
# the option. Only the updates get it: the physics programs' Warp calls were not measured
# under it.
UPDATE_COMPILER_OPTIONS = {"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}


class AgentConfig(Protocol):
    """The fields of an agent's config that the trainer reads."""

    horizon: int  # steps per action chunk (1: one action per step)
    discount: float  # gamma of the sampled chunk returns
    batch_size: int  # transitions per gradient step

    def validate(self) -> None: ...


class Agent(Protocol):
    """The trainer's view of an agent (see the module docstring)."""

    config: AgentConfig
    acting_paths: ClassVar[tuple[tuple[str, ...], ...]]

    @property
    def step(self) -> jax.Array: ...

    def pretrain(self, batch: Batch) -> tuple[Agent, dict[str, jax.Array]]: ...

    def update(
        self, batch: Batch, critic_only: bool = False
    ) -> tuple[Agent, dict[str, jax.Array]]: ...

    def sample_actions(self, obs: Any, key: jax.Array) -> jax.Array: ...


class ActorCritic(struct.PyTreeNode):
    """State of an off-policy actor-critic: named networks in ``params``, one Adam state per
    network in ``opt_state``, a Polyak-averaged ``target_critic``, the agent's own key."""

    rng: jax.Array
    params: dict[str, Params]
    target_critic: Params
    opt_state: dict[str, optax.OptState]
    step: jax.Array
    config: Any = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    # what `sample_actions` reads: all a policy directory keeps (`checkpoint.save_policy`)
    acting_paths: ClassVar[tuple[tuple[str, ...], ...]] = (("params", "actor"),)

    @property
    def encoder_paths(self) -> tuple[tuple[str, ...], ...]:
        """Where the agent's observation encoders' parameters are (attribute, then keys)."""
        return (
            ("params", "actor", "obs_encoder"),
            ("params", "critic", "obs_encoder"),
            ("target_critic", "obs_encoder"),
        )

    def with_pretrained_encoder(self) -> ActorCritic:
        """The agent with every encoder set to ``config.encoder.init_from``'s weights (the
        trainer calls it once, after creating the agent and before Stage I)."""
        source = self.config.encoder.init_from
        if not source:
            return self
        return with_encoder(self, self.encoder_paths, load_encoder(source), source)

    @property
    def tx(self) -> optax.GradientTransformation:
        """One optimiser for every network (each keeps its own state)."""
        return make_optimizer(self.config.learning_rate, self.config.grad_clip_norm)

    def apply_gradients(
        self, grads: dict[str, Params], names: tuple[str, ...]
    ) -> tuple[dict[str, Params], dict[str, optax.OptState]]:
        """One optimiser step on the networks `names`; the others keep params and state."""
        params, opt_state = dict(self.params), dict(self.opt_state)
        for name in names:
            updates, opt_state[name] = self.tx.update(grads[name], opt_state[name], params[name])
            params[name] = optax.apply_updates(params[name], updates)
        return params, opt_state

    def pretrain(self, batch: Batch) -> tuple[ActorCritic, dict[str, jax.Array]]:
        """Stage I on demonstrations: by default the full update (HIL-SERL's SAC has no
        behaviour-cloning phase); QC-FQL overrides it with flow matching and distillation."""
        return self.update(batch)
