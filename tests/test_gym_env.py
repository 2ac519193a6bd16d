"""The Gymnasium wrapper: Gymnasium's own API checker, seeding, pinned starts, the split of
terminated and truncated, and one compile per instance. One wrapper for the whole module, with a
3-step horizon, because compiling the MJX step takes tens of seconds on a CPU."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from iil_jax.envs import (  # noqa: E402
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    STATE_DIM,
    EnvConfig,
    InitialCondition,
)
from iil_jax.gym_env import ENV_ID, WindowInsertionGymEnv  # noqa: E402

HORIZON = 3
HOLD = np.array([0, 0, 0, 0, 0, 0, 1], np.float32)  # stay put, suction on


@pytest.fixture(scope="module")
def gym_env():
    env = WindowInsertionGymEnv(EnvConfig(horizon=HORIZON))
    yield env
    env.close()


@pytest.mark.filterwarnings("ignore:.*Box observation space m..imum value is")
def test_passes_gymnasium_env_checker(gym_env):
    check_env(gym_env, skip_render_check=True)


def test_spaces_follow_the_observation_spec(gym_env):
    obs_space = gym_env.observation_space
    assert obs_space["proprio"].shape == (PROPRIO_DIM,)
    assert obs_space["state"].shape == (STATE_DIM,)
    assert obs_space["state"].dtype == np.float32
    assert set(obs_space) == {"proprio", "state"}  # the default mode: no privileged key
    assert gym_env.action_space.shape == (7,)
    assert np.all(gym_env.action_space.low == -1) and np.all(gym_env.action_space.high == 1)
    obs, info = gym_env.reset(seed=0)
    assert obs_space.contains(obs)
    assert info["step"] == 0 and not info["success"]
    assert info["privileged"].shape == (PRIVILEGED_DIM,)


def test_seeds_and_pinned_starts(gym_env):
    first, _ = gym_env.reset(seed=5)
    again, _ = gym_env.reset(seed=5)
    other, _ = gym_env.reset(seed=6)
    np.testing.assert_array_equal(first["state"], again["state"])
    assert not np.array_equal(first["state"], other["state"])

    init = {"pos_offset": (0.002, 0.0, 0.0), "rot_offset_deg": (0.0, 0.0, 3.0)}
    pinned_a, info_a = gym_env.reset(seed=1, options={"init": init})
    pinned_b, info_b = gym_env.reset(seed=2, options={"init": InitialCondition.make(**init)})
    np.testing.assert_allclose(pinned_a["proprio"], pinned_b["proprio"], atol=1e-6)
    np.testing.assert_allclose(info_a["privileged"], info_b["privileged"], atol=1e-6)
    assert not np.allclose(pinned_a["proprio"], first["proprio"], atol=1e-4)
    # the state obs's pose is a seeded noisy estimate: the same start, seen with other noise
    pose = slice(PROPRIO_DIM, PROPRIO_DIM + 6)
    assert not np.allclose(pinned_a["state"][pose], pinned_b["state"][pose], atol=1e-3)
    np.testing.assert_allclose(pinned_a["state"][pose], info_a["privileged"][pose], atol=0.3)
    with pytest.raises(ValueError, match=r"options\['init'\]: rot_offset_deg: expected 3"):
        gym_env.reset(options={"init": {"rot_offset_deg": (0.0, 3.0)}})
    with pytest.raises(ValueError, match="friction: expected one value or 5"):
        InitialCondition.make(friction=(0.5, 0.6))


def test_truncates_at_the_horizon_without_terminating(gym_env):
    gym_env.reset(seed=3, options={"init": {}})  # the staging pose itself, panel held
    for t in range(1, HORIZON + 1):
        obs, reward, terminated, truncated, info = gym_env.step(HOLD)
        assert info["step"] == t and reward == 0.0 and not terminated
        assert truncated == (t == HORIZON)
        assert np.all(np.isfinite(obs["state"]))


def test_rejects_unknown_options(gym_env):
    with pytest.raises(ValueError, match="unknown keys"):
        gym_env.reset(options={"start": 1})
    with pytest.raises(ValueError, match="valid: pos_offset"):
        gym_env.reset(options={"init": {"yaw": 3.0}})


def test_compiled_once_per_instance(gym_env):
    """Runs after the others: random and pinned resets and all steps shared two programs."""
    gym_env.reset(seed=0)
    gym_env.step(gym_env.action_space.sample())
    assert gym_env.traces == {"reset": 1, "step": 1}


def test_registered_with_gymnasium():
    # construction only: nothing compiles before the first reset
    env = gymnasium.make(ENV_ID, cfg=EnvConfig(horizon=HORIZON))
    assert isinstance(env.unwrapped, WindowInsertionGymEnv)
    env.close()
