"""Shared fixtures: one env and one set of jitted functions per session, since compiling an MJX
control step takes tens of seconds on CPU. The jitted functions carry `chex.assert_max_traces`,
so any test that makes them retrace fails."""

from __future__ import annotations

import os

# 4 CPU devices for the sharded paths (tests/test_sharding.py), set before JAX starts a backend;
# everything else runs on the first of them, as on a one-device machine
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=4".strip()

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
