"""The simulated workcell: scene (MJCF) -> OSC (jnp torque law) -> env (reset/step) -> wrappers."""

from iil_jax.envs.config import (
    ACTION_DIM,
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    STATE_DIM,
    EnvConfig,
    InitialCondition,
)
from iil_jax.envs.osc import OSCConfig
from iil_jax.envs.scene import BUCK_SURFACES, SceneConfig
from iil_jax.envs.window_insertion import State, WindowInsertionEnv
from iil_jax.envs.wrappers import BatchEnv

__all__ = [
    "ACTION_DIM",
    "BUCK_SURFACES",
    "PRIVILEGED_DIM",
    "PROPRIO_DIM",
    "STATE_DIM",
    "BatchEnv",
    "EnvConfig",
    "InitialCondition",
    "OSCConfig",
    "SceneConfig",
    "State",
    "WindowInsertionEnv",
]
