"""Evaluation summaries: the Wilson interval and the failure-mode classification."""

from __future__ import annotations

import numpy as np

from iil_jax.training import evaluator as ev

FULL = 0.06


def _out(depth, force, success=None, terminated=None, diverged=None):
    n = len(depth)
    z = np.zeros(n, bool)
    return {
        "success": z if success is None else np.asarray(success),
        "steps": np.full(n, 100),
        "metrics": {
            "env/insertion_depth": np.asarray(depth, float),
            "env/max_contact_force": np.asarray(force, float),
        },
        "info": {
            "terminated": z if terminated is None else np.asarray(terminated),
            "diverged": z if diverged is None else np.asarray(diverged),
        },
    }


def test_wilson_interval_brackets_the_rate():
    lo, hi = ev.wilson_interval(93, 100)
    assert lo < 0.93 < hi and lo > 0.85 and hi < 0.97
    assert ev.wilson_interval(0, 10)[0] == 0.0 and ev.wilson_interval(10, 10)[1] == 1.0


def test_each_failure_mode_is_recognised():
    out = _out(
        depth=[-0.02, -0.001, 0.004, 0.03, 0.058, 0.06, 0.02, 0.01],
        force=[0.0, 20.0, 50.0, 80.0, 5.0, 0.0, 0.0, 0.0],
        success=[0, 0, 0, 0, 0, 1, 0, 0],
        terminated=[0, 0, 0, 0, 0, 1, 1, 0],
        diverged=[0, 0, 0, 0, 0, 0, 0, 1],
    )
    modes = ev.failure_modes(out, FULL)
    assert list(modes) == [
        "timeout",  # never reached the buck
        "entry_wedging",  # pressed against the face
        "entry_wedging",  # 4 mm in
        "mid_depth_jam",
        "unstable_seating",
        "success",
        "dropped",
        "diverged",
    ]
    row = ev.eval_row(out, FULL, control_dt=0.1)
    assert row["eval/success_rate"] == 1 / 8 and row["eval/episodes"] == 8
    assert row["eval/failure/entry_wedging"] == 2
    assert sum(row[f"eval/failure/{m}"] for m in ev.FAILURE_MODES) == 7
    assert row["eval/time_to_seat_s"] == 10.0
    assert (
        abs(row["eval/final_depth_mm"] - 1000 * np.mean(out["metrics"]["env/insertion_depth"]))
        < 1e-9
    )


def test_pooled_evaluations_count_every_episode_once():
    """`train.final_eval_rounds`: rounds of the held-out evaluation joined into one row."""
    a = _out(depth=[0.06, 0.03], force=[0.0, 80.0], success=[1, 0])
    b = _out(depth=[0.06, 0.06, -0.02], force=[0.0, 0.0, 0.0], success=[1, 1, 0])
    pooled = ev.pooled([a, b])
    assert pooled["success"].tolist() == [1, 0, 1, 1, 0]
    assert pooled["metrics"]["env/insertion_depth"].shape == (5,)
    row = ev.eval_row(pooled, FULL, control_dt=0.1)
    assert row["eval/episodes"] == 5 and row["eval/success_rate"] == 3 / 5
    assert row["eval/failure/mid_depth_jam"] == 1 and row["eval/failure/timeout"] == 1
    assert (row["eval/success_ci_low"], row["eval/success_ci_high"]) == ev.wilson_interval(3, 5)
    # one round is the evaluation itself
    assert ev.eval_row(ev.pooled([a]), FULL, 0.1) == ev.eval_row(a, FULL, 0.1)
