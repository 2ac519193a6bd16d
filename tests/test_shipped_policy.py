"""The policy shipped in experiments/policies/ still seats windows: a guard that a physics or
observation change does not silently break trained policies. When an intended change breaks it,
ship a retrained policy with the change (the policy's README.md says how it was made).

Marked ``slow``: on 2 CPU cores its compilation and full-horizon rollout took 168 s inside the
default suite and 247 s alone (8 episodes: 139 s alone), too much of that suite's 20 minutes."""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

from iil_jax import evaluate

SHIPPED = Path(__file__).resolve().parents[1] / "experiments" / "policies" / "qc_fql_state"


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the guard of a machine without GPU")
def test_the_shipped_policy_seats_12_of_16_held_out_starts_on_cpu():
    # 16 held-out starts (the evaluation key of its config), the agent alone, impl=jax on CPU
    report = evaluate.evaluate_checkpoint(SHIPPED, episodes=16)
    (seed,) = report["per_seed"]
    assert report["impl"] == "jax"
    seated = round(seed["success_rate"] * 16)
    assert seated >= 12, seed
