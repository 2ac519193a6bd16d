"""Shared fixtures: one env and one set of jitted functions per session, since compiling an MJX
control step takes tens of seconds on CPU. The jitted functions carry `chex.assert_max_traces`,
so any test that makes them retrace fails."""

from __future__ import annotations

import chex
import jax
import pytest

from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv


@pytest.fixture(scope="session")
def env() -> WindowInsertionEnv:
    return WindowInsertionEnv(EnvConfig())


@pytest.fixture(scope="session")
def jit_env(env):
    """Jitted single-world reset(key, init) (init always pinned) and step(state, action)."""
    reset = jax.jit(chex.assert_max_traces(env.reset, n=1))
    step = jax.jit(chex.assert_max_traces(env.step, n=1))
    return reset, step


@pytest.fixture(scope="session")
def batch_env(env) -> BatchEnv:
    return BatchEnv(env, num_envs=2)
