"""Held-out evaluation summaries: success with a 95% interval, time to seat, failure modes.

The jitted episode loop lives with the other phases in `iil_jax.train` (`evaluate`); this module
turns its per-episode outputs (numpy, after `device_get`) into the logged row.

Failure modes of an episode that did not seat, judged from where it ended (depth is the panel's
insertion depth: 0 at the buck's front face, the jamb depth, 60 mm, at the seat):

    diverged            the simulation blew up (detected, reset and counted by the env)
    dropped             suction lost and the panel fell below the seat
    unstable_seating    reached the seat (within `SEAT_BAND` of full depth) but never met the
                        success test: misaligned beyond the cosine bound, off-centre or moving
    mid_depth_jam       stuck between `ENTRY_BAND` and the seat band
    entry_wedging       stuck at the entry, less than `ENTRY_BAND` deep, or pressed against the
                        buck's face (contact force above `CONTACT_N`) without entering
    timeout             ended the horizon outside the buck and not touching it (an episode
                        that jammed and backed out again counts here; `peak_force` and the
                        hazard counts tell such episodes apart)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

FAILURE_MODES = (
    "entry_wedging",
    "mid_depth_jam",
    "unstable_seating",
    "timeout",
    "dropped",
    "diverged",
)
ENTRY_BAND = 0.01  # m: a panel less than 10 mm in is wedged at the entry
SEAT_BAND = 0.005  # m: within 5 mm of full depth the panel is at the seat
CONTACT_N = 1.0  # N: any buck surface pushing back this hard means the panel engaged


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def failure_modes(out: dict[str, Any], full_depth: float) -> np.ndarray:
    """Mode of each episode, ``str[N]``: one of `FAILURE_MODES`, or "success".

    `out` holds numpy arrays from the evaluation loop: ``success bool[N]``, ``metrics`` (the env's
    final per-episode metrics, leaves ``[N]``) and ``info`` (``terminated``/``diverged [N]``)."""
    m, info = out["metrics"], out["info"]
    depth = np.asarray(m["env/insertion_depth"])
    force = np.asarray(m["env/max_contact_force"])
    mode = np.full(depth.shape, "timeout", dtype=object)
    engaged = (depth > 0) | (force > CONTACT_N)
    mode[engaged] = "entry_wedging"
    mode[depth >= ENTRY_BAND] = "mid_depth_jam"
    mode[depth >= full_depth - SEAT_BAND] = "unstable_seating"
    mode[np.asarray(info["terminated"], bool)] = "dropped"  # terminal and not seated: it fell
    mode[np.asarray(info["diverged"], bool)] = "diverged"
    mode[np.asarray(out["success"], bool)] = "success"
    return mode.astype(str)


def summarise(out: dict[str, Any], full_depth: float, control_dt: float) -> dict[str, Any]:
    """The `eval/` row of one evaluation: rate, 95% interval, time to seat, failure counts."""
    success = np.asarray(out["success"], bool)
    n, k = success.size, int(success.sum())
    lo, hi = wilson_interval(k, n)
    modes = failure_modes(out, full_depth)
    steps = np.asarray(out["steps"])
    row: dict[str, Any] = {
        "eval/success_rate": k / n if n else math.nan,
        "eval/success_ci_low": lo,
        "eval/success_ci_high": hi,
        "eval/episodes": n,
        "eval/time_to_seat_s": float(np.median(steps[success]) * control_dt) if k else math.nan,
    }
    for name in FAILURE_MODES:
        row[f"eval/failure/{name}"] = int((modes == name).sum())
    # a graded signal where few episodes seat: how far the panel got, and how hard it pressed
    m = out["metrics"]
    row["eval/final_depth_mm"] = float(np.mean(m["env/insertion_depth"]) * 1000.0)
    row["eval/final_contact_force_n"] = float(np.mean(m["env/max_contact_force"]))
    if "hazard_steps" in out:  # hazard events over whole episodes (predicates.hazards)
        for name, count in out["hazard_steps"].items():
            row[f"eval/hazard_episodes/{name}"] = int((np.asarray(count) > 0).sum())
        row["eval/peak_contact_force_n"] = float(np.max(out["peak_force"]))
    return row
