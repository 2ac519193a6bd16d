"""Pure-functional Flax learners: QC-FQL (the paper's method), SAC (HIL-SERL) and BC baselines.

Every agent is one ``flax.struct.PyTreeNode`` with ``create(key, example_obs, act_dim, config)``,
a pure, scannable ``update(batch) -> (agent, info)`` and ``sample_actions(obs, key)``.
"""

from iil_jax.agents.bc import FlowBCAgent, FlowBCConfig, GaussianBCAgent, GaussianBCConfig
from iil_jax.agents.networks import EncoderConfig
from iil_jax.agents.qc_fql import QCFQLAgent, QCFQLConfig
from iil_jax.agents.sac import SACAgent, SACConfig

__all__ = [
    "EncoderConfig",
    "FlowBCAgent",
    "FlowBCConfig",
    "GaussianBCAgent",
    "GaussianBCConfig",
    "QCFQLAgent",
    "QCFQLConfig",
    "SACAgent",
    "SACConfig",
]
