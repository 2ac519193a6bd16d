"""Pure-functional Flax learners: QC-FQL (the paper's method), SAC (HIL-SERL) and flow BC.

Every agent is one ``flax.struct.PyTreeNode`` with the interface of `base.Agent`:
``create(key, example_obs, act_dim, config)``, pure and scannable ``pretrain(batch)`` and
``update(batch)``, and ``sample_actions(obs, key)``. `AGENTS` is the one registry: a method's
``agent`` kind (`config.METHODS`) names its class here, and the class names its config.
"""

from iil_jax.agents.base import ActorCritic, Agent, AgentConfig
from iil_jax.agents.bc import FlowBCAgent, FlowBCConfig
from iil_jax.agents.networks import EncoderConfig
from iil_jax.agents.qc_fql import QCFQLAgent, QCFQLConfig
from iil_jax.agents.sac import SACAgent, SACConfig

AGENTS: dict[str, type] = {"qc_fql": QCFQLAgent, "sac": SACAgent, "flow_bc": FlowBCAgent}
AGENT_CONFIGS: dict[str, type] = {"qc_fql": QCFQLConfig, "sac": SACConfig, "flow_bc": FlowBCConfig}

__all__ = [
    "AGENTS",
    "AGENT_CONFIGS",
    "ActorCritic",
    "Agent",
    "AgentConfig",
    "EncoderConfig",
    "FlowBCAgent",
    "FlowBCConfig",
    "QCFQLAgent",
    "QCFQLConfig",
    "SACAgent",
    "SACConfig",
]
