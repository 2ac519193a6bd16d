"""Held-out evaluation: the one episode loop, and its summaries.

`run_episodes` is the loop every caller shares: the trainer's evaluations, `python -m
iil_jax.evaluate` and its videos (with `record`, every step's pose for drawing). The agent acts
alone (no installer), one episode per world and no auto-reset; finished worlds are frozen where
they ended. `evaluate` is the trainer's held-out evaluation on `Protocol.eval_env`, and
`eval_row` turns its per-episode outputs (numpy, after `device_get`) into the logged `eval/` row.
`python -m iil_jax.evaluate` adds partially pinned starts (`Condition`, `starts`) in one program
(`make_evaluate`) and a per-episode report (`seed_report`).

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

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from iil_jax import config as config_lib
from iil_jax.envs import ACTION_DIM, BatchEnv, InitialCondition, State, scene
from iil_jax.installer import predicates
from iil_jax.pytree import where_worlds
from iil_jax.training import phases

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


def pooled(outs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Several evaluations' outputs as one: every leaf ``[n_i]`` joined over the episodes."""
    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)


def eval_row(out: dict[str, Any], full_depth: float, control_dt: float) -> dict[str, Any]:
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


# ---------------------------------------------------------------------------------- the loop
@struct.dataclass
class Episodes:
    """The loop's carry: the batched env state and each world's episode so far (``[n]``)."""

    state: State
    finished: jax.Array  # bool: the episode ended (frozen since)
    success: jax.Array  # bool: seated at some step
    steps: jax.Array  # int32: control steps taken
    chunk: jax.Array  # [n, h * A]: the open-loop chunk being executed
    index: jax.Array  # int32: the chunk's next step (h: plan a new one)
    hazard_steps: dict[str, jax.Array]  # int32 per hazard of `predicates.HAZARDS`
    peak_force: jax.Array  # N: the largest contact force so far
    key: jax.Array


def run_episodes(
    env: BatchEnv,
    agent: Any,
    state: State,
    key: jax.Array,
    horizon: int,
    max_steps: int,
    installer_cfg: Any,
    record: bool = False,
) -> dict[str, Any]:
    """Rolls the agent alone from the reset `state` until every world's episode has ended or
    `max_steps` control steps have passed; `horizon` is the agent's chunk length.

    Returns, leaves ``[n]``: success, steps, metrics (the final env metrics), info
    (terminated, truncated, diverged), hazard_steps (per hazard of `predicates.hazards`, steps
    on which it occurred) and peak_force (N, over the episode). With `record` (a scan of exactly
    `max_steps` steps instead of an early-exit loop) also ``frames``, every step's qpos
    ``[T+1, n, nq]``, alive ``[T+1, n]`` (the frame belongs to the episode), depth (m) and
    contact force (N) ``[T+1, n]``, the reset state first."""
    n = env.num_envs

    def step(c: Episodes) -> Episodes:
        key, key_a = jax.random.split(c.key)
        need = c.index >= horizon
        chunk = jnp.where(need[:, None], agent.sample_actions(c.state.obs, key_a), c.chunk)
        index = jnp.where(need, 0, c.index)
        action = chunk.reshape(-1, horizon, ACTION_DIM)[jnp.arange(n), index]
        # finished worlds are frozen where they ended (Warp's shared buffers: scratch)
        nxt = where_worlds(c.finished, c.state, env.step_worlds(c.state, action))  # no reset
        live = ~c.finished
        events = predicates.hazards(installer_cfg, nxt.metrics, c.state.info["attached"])
        force = nxt.metrics["env/max_contact_force"]
        return Episodes(
            state=nxt,
            finished=c.finished | (nxt.done > 0),
            success=c.success | (live & (nxt.info["success"] > 0)),
            steps=c.steps + live.astype(jnp.int32),
            chunk=chunk,
            index=index + 1,
            hazard_steps={
                k: v + (live & events[k]).astype(jnp.int32) for k, v in c.hazard_steps.items()
            },
            peak_force=jnp.where(live, jnp.maximum(c.peak_force, force), c.peak_force),
            key=key,
        )

    start = Episodes(
        state=state,
        finished=jnp.zeros(n, bool),
        success=jnp.zeros(n, bool),
        steps=jnp.zeros(n, jnp.int32),
        chunk=jnp.zeros((n, horizon * ACTION_DIM)),
        index=jnp.full((n,), horizon, jnp.int32),
        hazard_steps={k: jnp.zeros(n, jnp.int32) for k in predicates.HAZARDS},
        peak_force=state.metrics["env/max_contact_force"],
        key=key,
    )
    frames = None
    if record:

        def frame(c: Episodes, alive: jax.Array) -> dict[str, jax.Array]:
            m = c.state.metrics
            return {
                "qpos": c.state.data.qpos,
                "alive": alive,
                "depth": m["env/insertion_depth"],
                "force": m["env/max_contact_force"],
            }

        def body(c, _):
            nxt = step(c)
            return nxt, frame(nxt, ~c.finished)

        end, frames = jax.lax.scan(body, start, None, length=max_steps)
        first = frame(start, jnp.ones(n, bool))
        frames = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, frames)
    else:

        def cond(c: Episodes) -> jax.Array:
            return ~jnp.all(c.finished) & (c.state.info["step"].max() < max_steps)

        end = jax.lax.while_loop(cond, step, start)
    out = {
        "success": end.success,
        "steps": end.steps,
        "metrics": end.state.metrics,
        "info": {k: end.state.info[k] for k in ("terminated", "truncated", "diverged")},
        "hazard_steps": end.hazard_steps,
        "peak_force": end.peak_force,
    }
    if frames is not None:
        out["frames"] = frames
    return out


def evaluate(p, agent: Any, key: jax.Array, init: InitialCondition | None = None) -> dict:
    """The trainer's held-out evaluation on `p.eval_env` (a `phases.Protocol`): one episode per
    world from `key`'s starts, as `run_episodes` returns them.

    `init` pins the starts: one `InitialCondition` for every episode, or a batched one (leaves
    with a leading `eval_episodes` axis); by default each episode draws the scene's
    randomisation from `key`."""
    key_reset, key_act = jax.random.split(key)
    env = p.eval_env
    if init is not None and jnp.ndim(init.friction) == 1:
        init = jax.tree.map(lambda x: jnp.broadcast_to(x, (env.num_envs, *jnp.shape(x))), init)
    state = env.reset(key_reset, init)
    return run_episodes(env, agent, state, key_act, p.horizon, p.cfg.env.horizon, p.cfg.installer)


PIN_FIELDS = ("pos_offset", "rot_offset_deg", "friction")


# ---------------------------------------------------------------------------------- pinned starts
@dataclasses.dataclass(frozen=True)
class Condition:
    """Which parts of the start are pinned (None: drawn from the scene's randomisation).

    pos_offset_mm: (3,) mm, world frame; rot_offset_deg: (3,) deg rotation vector; friction: one
    Coulomb coefficient for every buck surface."""

    pos_offset_mm: tuple[float, float, float] | None = None
    rot_offset_deg: tuple[float, float, float] | None = None
    friction: float | None = None

    def validate(self, env_cfg) -> None:
        """Raises ConfigError for a start the scene cannot hold (inside the buck, mu < 0)."""
        if self.friction is not None and not (math.isfinite(self.friction) and self.friction >= 0):
            raise config_lib.ConfigError(f"--friction {self.friction!r}: need a finite mu >= 0")
        pos = np.abs(np.asarray(self.pos_offset_mm or (0.0, 0.0, 0.0))) / 1000.0
        rot = np.abs(np.asarray(self.rot_offset_deg or (0.0, 0.0, 0.0)))
        if not (np.isfinite(pos).all() and np.isfinite(rot).all()):
            raise config_lib.ConfigError("--pos-offset/--rot-offset: need finite numbers")
        # the same bound EnvConfig.validate puts on the randomisation: a start whose leading
        # corner is already inside the buck is a blown-up contact, not an episode
        pos_max = pos.max() if self.pos_offset_mm else env_cfg.pos_noise
        rot_max = rot.max() if self.rot_offset_deg else env_cfg.rot_noise_deg
        lead = 2 * scene.PANEL_HALF_WIDTH * np.sin(np.deg2rad(rot_max)) + pos_max
        if lead >= env_cfg.scene.staging_gap:
            raise config_lib.ConfigError(
                f"pinned start: the panel's leading corner would move {lead * 1000:.1f} mm "
                f"forward, beyond the {env_cfg.scene.staging_gap * 1000:.0f} mm gap to the buck "
                "at the staging pose; use smaller --pos-offset/--rot-offset"
            )

    def arrays(self) -> tuple[InitialCondition, jax.Array]:
        """(pinned values as one unbatched InitialCondition, (3,) bool mask of pinned fields)."""
        pin = InitialCondition.make(
            pos_offset=np.asarray(self.pos_offset_mm or (0.0, 0.0, 0.0)) / 1000.0,
            rot_offset_deg=self.rot_offset_deg or (0.0, 0.0, 0.0),
            friction=0.0 if self.friction is None else self.friction,
        )
        mask = jnp.asarray(
            [self.pos_offset_mm is not None, self.rot_offset_deg is not None,
             self.friction is not None]
        )  # fmt: skip
        return pin, mask

    def to_json(self) -> dict[str, Any]:
        return {
            "randomised": [
                f for f, v in zip(PIN_FIELDS, dataclasses.astuple(self), strict=True) if v is None
            ],
            **{k: v for k, v in dataclasses.asdict(self).items() if v is not None},
        }


def starts(env, key_reset: jax.Array, n: int, pin: InitialCondition, mask: jax.Array):
    """Batched InitialCondition ``[n]``: the scene's draw for each world, pinned fields replaced.

    The draw is the one `BatchEnv.reset(key_reset)` makes without `init` (world i's key is
    ``split(key_reset, n)[i]``, its condition drawn from that key's first split), so with
    nothing pinned the episodes are exactly the trainer's held-out ones."""
    keys = jax.random.split(key_reset, n)
    drawn = jax.vmap(lambda k: env.sample_initial_condition(jax.random.split(k)[0]))(keys)
    fields = [
        jnp.where(m, jnp.broadcast_to(p, d.shape), d)
        for m, p, d in zip(mask, (pin.pos_offset, pin.rot_offset_deg, pin.friction),
                           (drawn.pos_offset, drawn.rot_offset_deg, drawn.friction), strict=True)
    ]  # fmt: skip
    return InitialCondition(*fields)


@functools.lru_cache(maxsize=4)
def make_evaluate(cfg: config_lib.Config, n: int):
    """Jitted ``evaluate(agent, key, pin, mask) -> dict`` of ``n`` held-out episodes (cached per
    config: evaluating another checkpoint or condition of the same run compiles nothing new).

    The episode loop is the trainer's own (`evaluate`, which also counts
    hazards per step); this adds the partially pinned starts: one program serves randomised and
    pinned starts (`pin`, `mask` are traced). Outputs as the trainer's, plus ``start`` (the
    episodes' InitialCondition, leaves ``[n, 3]`` / ``[n, 5]``). `cfg.train.eval_episodes`
    must be `n`."""
    p = phases.protocol(cfg, split_worlds=False)

    def run(agent, key, pin, mask):
        init = starts(p.env, jax.random.split(key)[0], n, pin, mask)
        return {**evaluate(p, agent, key, init), "start": init}

    return jax.jit(run)


def seed_report(out: dict[str, Any], full_depth: float, control_dt: float) -> dict[str, Any]:
    """One seed's report (JSON-ready) from `make_evaluate`'s numpy outputs: the trainer's
    `eval/` row (`eval_row`) with per-episode detail."""
    row = eval_row(out, full_depth, control_dt)
    success = np.asarray(out["success"], bool)
    steps = np.asarray(out["steps"])
    modes = failure_modes(out, full_depth)
    seat_s = steps[success] * control_dt
    start = out["start"]
    hazards = {
        k: {"steps": int(v.sum()), "episodes": int((v > 0).sum())}
        for k, v in ((k, np.asarray(out["hazard_steps"][k])) for k in predicates.HAZARDS)
    }
    any_hazard = np.any([np.asarray(out["hazard_steps"][k]) > 0 for k in predicates.HAZARDS], 0)
    return {
        "episodes": int(success.size),
        "successes": int(success.sum()),
        "success_rate": row["eval/success_rate"],
        "success_ci95": [row["eval/success_ci_low"], row["eval/success_ci_high"]],
        "failures": {m: row[f"eval/failure/{m}"] for m in FAILURE_MODES},
        "time_to_seat_s": {
            "mean": float(seat_s.mean()) if seat_s.size else None,
            "median": float(np.median(seat_s)) if seat_s.size else None,
        },
        "hazards": hazards,
        "episodes_with_hazard": int(any_hazard.sum()),
        "final_depth_mm_mean": row["eval/final_depth_mm"],
        "final_contact_force_n_mean": row["eval/final_contact_force_n"],
        "peak_contact_force_n": {
            "mean": float(np.mean(out["peak_force"])),
            "max": float(np.max(out["peak_force"])),
        },
        "per_episode": {
            "outcome": modes.tolist(),
            "steps": steps.tolist(),
            "peak_contact_force_n": np.round(np.asarray(out["peak_force"]), 2).tolist(),
            "hazard_steps": {k: np.asarray(out["hazard_steps"][k]).tolist() for k in hazards},
            "start": {
                "pos_offset_mm": np.round(np.asarray(start.pos_offset) * 1000, 3).tolist(),
                "rot_offset_deg": np.round(np.asarray(start.rot_offset_deg), 3).tolist(),
                "friction": np.round(np.asarray(start.friction), 4).tolist(),
            },
        },
    }
