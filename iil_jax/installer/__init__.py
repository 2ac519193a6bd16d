"""The scripted installer (paper Sec. 3.2): an expert policy with privileged state, the takeover
predicates it watches, and the control-sharing wrapper that lets it take over from the agent.

    config.py      InstallerConfig (every threshold) and HUMAN_AIM
    perception.py  Geometry and Cues: what the installer sees, and the geometry it judges by
    predicates.py  the five takeover predicates and the hazards, over those cues
    expert.py      the expert: align, insert, seat; retract, pivot left/right, wiggle
    rollouts.py    batched expert rollouts (demonstrations) and evaluation, one program each
    sharing.py     ControlSharing over a BatchEnv, and the action-chunk queue
"""

from iil_jax.installer.config import HUMAN_AIM, InstallerConfig
from iil_jax.installer.expert import (
    PHASES,
    ExpertMemory,
    Installer,
    expert_action,
    expert_policy,
    init_expert,
)
from iil_jax.installer.perception import Cues, Geometry
from iil_jax.installer.predicates import HAZARDS, PREDICATES, WatchMemory
from iil_jax.installer.rollouts import evaluate_expert, expert_rollout, init_carry
from iil_jax.installer.sharing import ChunkQueue, ControlSharing, SharingState, next_chunk_action

__all__ = [
    "HAZARDS",
    "HUMAN_AIM",
    "PHASES",
    "PREDICATES",
    "ChunkQueue",
    "ControlSharing",
    "Cues",
    "ExpertMemory",
    "Geometry",
    "Installer",
    "InstallerConfig",
    "SharingState",
    "WatchMemory",
    "evaluate_expert",
    "expert_action",
    "expert_policy",
    "expert_rollout",
    "init_carry",
    "init_expert",
    "next_chunk_action",
]
