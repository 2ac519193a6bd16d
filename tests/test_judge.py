"""Judging predicates by their consequences: the labels against a plain loop, and fork-and-roll
on pinned starts in the real env (an aligned push needs no help, a 5 deg yaw jam does)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.envs import InitialCondition
from iil_jax.installer import judge
from iil_jax.installer import predicates as P
from iil_jax.installer.expert import Installer


def _judge_loop(fired, hazard, live, seated):
    """The definition of `judge.judge`, one firing at a time."""
    steps, worlds = fired.shape
    necessary = n_fired = caught = failed = 0
    for b in range(worlds):
        hz = [t for t in range(steps) if hazard[t, b] and live[t, b]]
        end = sum(live[:, b])
        fail = bool(hz) or not seated[b]
        fail_step = hz[0] if hz else end
        failed += fail
        onsets = [
            t for t in range(steps) if fired[t, b] and live[t, b] and not (t and fired[t - 1, b])
        ]
        n_fired += len(onsets)
        necessary += sum(1 for t in onsets if not seated[b] or any(h >= t for h in hz))
        caught += fail and any(t <= fail_step for t in onsets)
    return n_fired, necessary, caught, failed


def test_labels_match_a_python_loop():
    rng = np.random.default_rng(0)
    steps, worlds = 30, 40
    fired = rng.random((steps, worlds)) < 0.15
    hazard = rng.random((steps, worlds)) < 0.03
    ends = rng.integers(5, steps + 1, worlds)
    live = np.arange(steps)[:, None] < ends[None]
    seated = rng.random(worlds) < 0.6
    out = judge.judge({"p": fired}, hazard, live, seated)["p"]
    n_fired, necessary, caught, failed = _judge_loop(fired, hazard, live, seated)
    assert (out["fired"], out["necessary"], out["failed_episodes"]) == (n_fired, necessary, failed)
    assert out["precision"] == pytest.approx(necessary / n_fired)
    assert out["recall"] == pytest.approx(caught / failed)
    # nothing fired, nothing failed: undefined, not 0 or 1
    quiet = judge.judge({"p": np.zeros_like(fired)}, np.zeros_like(hazard), live, np.ones(worlds))
    assert np.isnan(quiet["p"]["precision"]) and np.isnan(quiet["p"]["recall"])


@pytest.mark.slow  # ~2.5 min on 2 CPU cores (unaided MJX rollouts from pinned starts)
def test_fork_and_roll_on_pinned_starts(env, batch_env):
    """Fork both worlds at their start and push straight in, unaided: the aligned panel seats
    (a takeover there would have been unnecessary), the 5 deg yawed one jams (necessary); the
    calibrated predicates stay quiet on the first and catch the second."""
    installer = Installer.make(env)
    inits = [InitialCondition.make(), InitialCondition.make((0, 0, 0), (0, 0, 5.0))]
    init = jax.tree.map(lambda *x: jnp.stack(x), *inits)
    state = batch_env.reset(jax.random.key(0), init)
    roll = jax.jit(
        lambda s, k: judge.unaided_rollout(installer, batch_env, judge.push_pilot(1.0), s, k, 30)
    )
    rec = jax.device_get(roll(state, jax.random.key(1)))
    np.testing.assert_array_equal(rec["seated"], [True, False])
    fork = np.zeros(rec["live"].shape, bool)
    fork[0] = True  # a firing at each world's start
    labels = [
        judge.judge({"fork": fork[:, [b]]}, rec["hazard"][:, [b]], rec["live"][:, [b]],
                    rec["seated"][[b]])["fork"]
        for b in range(2)
    ]  # fmt: skip
    assert labels[0]["fired"] == 1 and labels[0]["necessary"] == 0  # unnecessary
    assert labels[1]["fired"] == 1 and labels[1]["necessary"] == 1  # necessary
    fired = jax.device_get(
        jax.jit(lambda c, live: judge.replay_predicates(installer.cfg, installer.geom, c, live))(
            rec["cues"], rec["live"]
        )
    )
    assert not any(v[:, 0].any() for v in fired.values())  # the aligned push: silent
    jam = judge.judge({k: v[:, [1]] for k, v in fired.items()}, rec["hazard"][:, [1]],
                      rec["live"][:, [1]], rec["seated"][[1]])["any"]  # fmt: skip
    assert jam["fired"] >= 1 and jam["precision"] == 1.0 and jam["recall"] == 1.0
    assert set(fired) == set(P.PREDICATES)
