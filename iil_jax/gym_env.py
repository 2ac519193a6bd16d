"""A Gymnasium view of one window-insertion world, for RL libraries outside JAX.

Numpy in and out; the MJX physics runs in two jitted functions (reset, step), each compiled once
per instance (tens of seconds on a CPU, then milliseconds per call). Gymnasium is an optional
dependency: ``pip install gymnasium``.

    from iil_jax.gym_env import WindowInsertionGymEnv
    env = WindowInsertionGymEnv(EnvConfig(horizon=200))
    obs, info = env.reset(seed=0)                       # randomised start (paper's ranges)
    obs, info = env.reset(options={"init": {"rot_offset_deg": (0, 0, 3.0)}})   # pinned start
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Also registered as ``gymnasium.make("iil_jax/WindowInsertion-v0", cfg=...)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from iil_jax.envs.config import EnvConfig, InitialCondition
from iil_jax.envs.window_insertion import State, WindowInsertionEnv

ENV_ID = "iil_jax/WindowInsertion-v0"


def _space(shape: tuple[int, ...], dtype: Any) -> spaces.Box:
    if np.dtype(dtype) == np.uint8:
        return spaces.Box(0, 255, shape, np.uint8)
    return spaces.Box(-np.inf, np.inf, shape, np.float32)


def _as_initial_condition(init: InitialCondition | Mapping[str, Any]) -> InitialCondition:
    if isinstance(init, InitialCondition):
        return init
    unknown = set(init) - {"pos_offset", "rot_offset_deg", "friction"}
    if unknown:
        raise ValueError(
            f"options['init']: unknown keys {sorted(unknown)}; valid: pos_offset (m, 3), "
            "rot_offset_deg (deg, 3), friction (scalar or one per buck surface)"
        )
    try:
        return InitialCondition.make(**init)
    except ValueError as e:
        raise ValueError(f"options['init']: {e}") from e


class WindowInsertionGymEnv(gymnasium.Env):
    """One :class:`WindowInsertionEnv` world as a ``gymnasium.Env``.

    Observation: a ``Dict`` of the env's observation (``observation_spec``): ``proprio
    float32[18]``, plus ``state float32[30]`` in state mode (proprio, the noisy pose estimate,
    the flange wrench), ``privileged float32[41]`` in privileged mode, or ``wrist`` / ``side``
    ``uint8[128, 128, 3]`` in pixels mode. ``info['privileged']`` is the exact task state in
    every mode (for analysis; a policy that reads it is a privileged one).
    Action: ``Box(-1, 1, (7,))`` = ``[dp, dr, g]`` (scaled by the env to 0.025 m and 5 deg per
    step; ``g > 0`` holds suction). Reward 1 at seating. ``terminated`` at success or a dropped
    panel; ``truncated`` at the horizon or when the physics diverged.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 10}

    def __init__(self, cfg: EnvConfig | None = None):
        self.env = WindowInsertionEnv(EnvConfig() if cfg is None else cfg)
        self.observation_space = spaces.Dict(
            {k: _space(shape, dtype) for k, (shape, dtype) in self.env.observation_spec().items()}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (self.env.action_size,), np.float32)
        self.traces = {"reset": 0, "step": 0}  # each stays 1: one compile per instance
        self._reset = jax.jit(self._reset_world)
        self._step = jax.jit(self._step_world)
        self._state: State | None = None

    # The random and the pinned start share one program: the start is always passed in, and
    # `pinned` picks it over the sampled one, so neither option triggers a second compile.
    def _reset_world(self, key: jax.Array, init: InitialCondition, pinned: jax.Array) -> State:
        self.traces["reset"] += 1
        key_init, key_reset = jax.random.split(key)
        sampled = self.env.sample_initial_condition(key_init)
        init = jax.tree.map(lambda a, b: jnp.where(pinned, a, b), init, sampled)
        return self.env.reset(key_reset, init)

    def _step_world(self, state: State, action: jax.Array) -> State:
        self.traces["step"] += 1
        return self.env.step(state, action)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``options={'init': InitialCondition | dict}`` pins its start
        (``dict``: keyword arguments of :meth:`InitialCondition.make`)."""
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"init"}
        if unknown:
            raise ValueError(f"reset options: unknown keys {sorted(unknown)}; valid: init")
        pinned = options.get("init") is not None
        init = _as_initial_condition(options["init"]) if pinned else InitialCondition.make()
        # the JAX key comes from Gymnasium's seeded generator, so reset(seed=s) is reproducible
        key = jax.random.key(int(self.np_random.integers(2**31 - 1)))
        self._state = self._reset(key, init, jnp.asarray(pinned))
        return self._observation(), self._info()

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = jnp.asarray(np.asarray(action, np.float32).reshape(self.action_space.shape))
        self._state = self._step(self._state, action)
        info = self._state.info
        return (
            self._observation(),
            float(self._state.reward),
            bool(info["terminated"] > 0),
            bool(info["truncated"] > 0),
            self._info(),
        )

    def _observation(self) -> dict[str, np.ndarray]:
        # copies: the caller may keep or modify them across steps
        return {k: np.array(self._state.obs[k]) for k in self.observation_space.spaces}

    def _info(self) -> dict[str, Any]:
        info = self._state.info
        out = {
            "step": int(info["step"]),
            "success": bool(info["success"] > 0),
            "diverged": bool(info["diverged"] > 0),
            "privileged": np.array(info["privileged"]),
        }
        out.update({k: float(v) for k, v in self._state.metrics.items()})
        return out


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=WindowInsertionGymEnv)
