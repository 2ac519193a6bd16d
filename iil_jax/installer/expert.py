"""The scripted installer's hands: a pure, vmappable expert policy with privileged state.

    memory = init_expert(installer, state, key_aim)
    action, memory = expert_action(installer, state, key_act, memory)  # one world; vmap freely

A skilled installer's routine as a small state machine over the true task state (`Cues`):

    align    square the panel up before the buck (lateral and angular error -> ~0), pause at
             the standoff, then
    insert   push along the insertion axis while holding the alignment;
    seat     near the stop, press lightly until the panel rests (success ends the episode);
    retract  when insertion stalls in contact: back out partially,
    pivot    swing the panel a little left *or* right (drawn at random: the two recoveries of a
             diagonal wedge are both valid, so the data are multimodal),
    wiggle   rock it about the same axis while pushing on, then insert again.

Motions are commanded as a desired *panel* displacement per step (proportional to the error, so
the relative action converges instead of accumulating a drift), converted to the env's suction-face
action: a rotation w about the face moves the panel centre by w x r (r: face -> centre), which the
translation cancels. Actions saturate at 25 mm / 5 deg per axis.

The expert reads the true task state (privileged), but it may aim imperfectly: a per-episode aim
error (`InstallerConfig.aim_*`, e.g. `HUMAN_AIM`) makes it square the panel up to a slightly wrong
pose, so it jams as a human would and recovers; each recovery shrinks the aim error (it has felt
the jam). With a perfect aim it does not jam (measured).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax.envs.window_insertion import State, WindowInsertionEnv
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.config import InstallerConfig
from iil_jax.installer.perception import Cues, Geometry

PHASES = ("align", "insert", "seat", "retract", "pivot", "wiggle")
ALIGN, INSERT, SEAT, RETRACT, PIVOT, WIGGLE = range(len(PHASES))
RECOVERY_PHASES = (RETRACT, PIVOT, WIGGLE)

PROGRESS = 5e-4  # m of new depth that counts as progress of a push
EASE_OFF = 0.002  # m per step backed off while in contact and off square, so the panel can turn
APPROACH_SPEED = 0.01  # m per step, at most, while aligning, retracting and pivoting
APPROACH_TILT_DEG = 1.0  # close in only once this square: a 1 deg swing sweeps a corner 4 mm
STANDOFF_TOL = 0.002  # m around the standoff that counts as being there
RETRACT_STEPS = 8  # longest retraction (a 12 mm one takes 2-3 steps; a held panel gives up)


@dataclasses.dataclass(frozen=True)
class Installer:
    """Static handle of the scripted installer: its env, thresholds and the scene geometry.

    Hashable host object; close over it (or pass it as a static argument) under jit."""

    env: WindowInsertionEnv
    cfg: InstallerConfig
    geom: Geometry

    @classmethod
    def make(cls, env: WindowInsertionEnv, cfg: InstallerConfig | None = None) -> Installer:
        cfg = cfg or InstallerConfig()
        cfg.validate()
        return cls(env=env, cfg=cfg, geom=Geometry.from_env(env))

    def observe(self, state: State) -> Cues:
        return perception.observe(state)


@struct.dataclass
class ExpertMemory:
    """The expert's carried phase and memory for one world (all scalars).

    phase: index into PHASES; phase_steps: steps spent in it; best_depth (m): depth of the
    current push's last counted progress (`PROGRESS` deeper than the one before);
    since_progress: steps since then; pivot_dir: +1 (left,
    +rotation) or -1 (right) of the current recovery; pivot_axis: 0 roll, 1 pitch, 2 yaw;
    retract_to (m): depth the retraction aims for; recoveries: recoveries this episode;
    aim_pos (3,) m and aim_rot (3,) rad: the pose the expert believes is square (its aim error).
    """

    phase: jax.Array
    phase_steps: jax.Array
    best_depth: jax.Array
    since_progress: jax.Array
    pivot_dir: jax.Array
    pivot_axis: jax.Array
    retract_to: jax.Array
    recoveries: jax.Array
    aim_pos: jax.Array
    aim_rot: jax.Array


def init_memory(cfg: InstallerConfig, geom: Geometry, cues: Cues, key: jax.Array) -> ExpertMemory:
    """Memory at the start of an episode: aligning, with this episode's aim error drawn."""
    i32 = lambda v: jnp.asarray(v, jnp.int32)
    key_pos, key_rot = jax.random.split(key)
    unit = lambda k: jax.random.uniform(k, (3,), minval=-1.0, maxval=1.0)
    aim_pos = unit(key_pos) * jnp.array([0.0, cfg.aim_lateral, cfg.aim_lateral])
    rot_scale = jnp.deg2rad(jnp.array([cfg.aim_roll_deg, cfg.aim_tilt_deg, cfg.aim_tilt_deg]))
    return ExpertMemory(
        phase=i32(ALIGN),
        phase_steps=i32(0),
        best_depth=cues.depth(geom).astype(jnp.float32),
        since_progress=i32(0),
        pivot_dir=jnp.ones((), jnp.float32),
        pivot_axis=i32(2),
        retract_to=jnp.zeros((), jnp.float32),
        recoveries=i32(0),
        aim_pos=aim_pos.astype(jnp.float32),
        aim_rot=(unit(key_rot) * rot_scale).astype(jnp.float32),
    )


def init_expert(installer: Installer, state: State, key: jax.Array) -> ExpertMemory:
    """`init_memory` for an env state."""
    return init_memory(installer.cfg, installer.geom, installer.observe(state), key)


def servo(
    cfg: InstallerConfig,
    geom: Geometry,
    cues: Cues,
    advance: jax.Array,
    rot_target: jax.Array,
    pos_target: jax.Array,
    gain: jax.Array | float | None = None,
) -> jax.Array:
    """Action (7,) moving the panel by `advance` m along the insertion axis while driving its
    lateral error (y, z of `pos_err`) to those of `pos_target` (3,) and its rotation error to
    `rot_target` (rad rotvec, (3,)), suction held."""
    gain = cfg.align_gain if gain is None else gain
    omega = -gain * (cues.rot_err - rot_target)
    omega = jnp.clip(omega, -geom.max_delta_rot, geom.max_delta_rot)
    lateral = -gain * (cues.pos_err[1:] - pos_target[1:])
    move = jnp.concatenate([advance[None], lateral])
    lever = jnp.asarray(geom.seat_pos) + cues.pos_err - cues.tcp_pos  # face -> panel centre
    dp = move - jnp.cross(omega, lever)
    action = jnp.concatenate([dp / geom.max_delta_pos, omega / geom.max_delta_rot, jnp.ones(1)])
    return jnp.clip(action, -1.0, 1.0)


def regrip_action(geom: Geometry, cues: Cues) -> jax.Array:
    """Suction lost: bring the cup back onto its spot on the panel, suction commanded (7,)."""
    dp = jnp.clip(cues.slip / geom.max_delta_pos, -1.0, 1.0)
    return jnp.concatenate([dp, jnp.zeros(3), jnp.ones(1)])


def aligned(cfg: InstallerConfig, cues: Cues, aim_pos: jax.Array, aim_rot: jax.Array) -> jax.Array:
    """Square and centred (as far as the expert can tell: relative to its aim) and at rest."""
    lat = jnp.linalg.norm(cues.pos_err[1:] - aim_pos[1:])
    rot = cues.rot_err - aim_rot
    roll = jnp.rad2deg(jnp.abs(rot[0]))
    tilt = jnp.rad2deg(jnp.max(jnp.abs(rot[1:])))
    speed = jnp.linalg.norm(cues.lin_vel)
    return (
        (lat < cfg.align_lateral)
        & (roll < cfg.align_roll_deg)
        & (tilt < cfg.align_tilt_deg)
        & (speed < cfg.align_speed)
    )


def wedge_axis(cues: Cues) -> jax.Array:
    """Axis (0 roll, 1 pitch, 2 yaw) of the misalignment that jams: the largest of roll (weighted
    4x: its corner sweep is 0.25 m vs 0.06 m) and the tilts. int32 ()."""
    weighted = jnp.abs(cues.rot_err) * jnp.array([4.0, 1.0, 1.0])
    return jnp.argmax(weighted).astype(jnp.int32)


def square(
    cfg: InstallerConfig, cues: Cues, aim_pos: jax.Array, aim_rot: jax.Array, slack_deg=0.0
) -> jax.Array:
    """Close enough to square (by the expert's aim) to keep pushing: a panel pushed while off by
    more jams or levers itself over the jamb edge instead of sliding."""
    lat = jnp.max(jnp.abs(cues.pos_err[1:] - aim_pos[1:]))
    tilt = perception.tilt_deg(cues.rot_err - aim_rot)
    return (lat < cfg.push_lateral) & (tilt < cfg.push_tilt_deg + slack_deg)


def ready_to_insert(
    cfg: InstallerConfig, geom: Geometry, cues: Cues, mem: ExpertMemory
) -> jax.Array:
    """Aligning, squared up (by its aim) and at rest at the standoff: the next step would push."""
    lead = perception.leading_depth(geom, cues)
    at_standoff = jnp.abs(lead + cfg.standoff) < STANDOFF_TOL
    return (mem.phase == ALIGN) & aligned(cfg, cues, mem.aim_pos, mem.aim_rot) & at_standoff


def _phase_actions(
    cfg: InstallerConfig, geom: Geometry, cues: Cues, mem: ExpertMemory, contact: jax.Array
) -> jax.Array:
    """The action (7,) of every phase, ``[len(PHASES), 7]``, for the memory `mem` of the phase
    just decided (align, insert, seat, retract, pivot, wiggle, in `PHASES` order)."""
    depth, full = cues.depth(geom), geom.full_depth
    lead = perception.leading_depth(geom, cues)
    gain = cfg.align_gain
    axis_vec = jax.nn.one_hot(mem.pivot_axis, 3)
    to = lambda target, limit: jnp.clip(gain * (target - depth), -limit, limit)
    # align: square up where it is (a 5 deg panel sweeps 22 mm of the 50 mm staging gap), then
    # close in to the standoff once the corners cannot reach the buck on the way
    aim_pos, aim_rot = mem.aim_pos, mem.aim_rot
    tilt = perception.tilt_deg(cues.rot_err - aim_rot)
    closing = jnp.clip(gain * (-cfg.standoff - lead), -APPROACH_SPEED, APPROACH_SPEED)
    approach = jnp.where(tilt < APPROACH_TILT_DEG, closing, 0.0)
    align_act = servo(cfg, geom, cues, approach, aim_rot, aim_pos)
    # push only while square; in contact and off square, ease off so the panel can turn back
    hold = jnp.where(contact, -EASE_OFF, 0.0)
    push = jnp.where(square(cfg, cues, aim_pos, aim_rot), cfg.push_step, hold)
    insert_act = servo(cfg, geom, cues, push, aim_rot, aim_pos)
    seat_advance = to(full + cfg.seat_preload, cfg.push_step)
    seat_act = servo(cfg, geom, cues, seat_advance, aim_rot, aim_pos)
    # retracting: follow the panel's own rotation (half gain) so it backs out of the wedge freely
    back = jnp.clip(gain * (mem.retract_to - lead), -APPROACH_SPEED, APPROACH_SPEED)
    retract_act = servo(cfg, geom, cues, back, aim_rot, aim_pos, gain=0.5 * gain)
    # a roll pivot sweeps the corners 4x further than a yaw/pitch one of the same angle
    pivot_size = jnp.deg2rad(cfg.pivot_deg) * jnp.where(mem.pivot_axis == 0, 0.25, 1.0)
    pivot_rot = aim_rot + mem.pivot_dir * pivot_size * axis_vec
    pivot_act = servo(cfg, geom, cues, back, pivot_rot, aim_pos)
    swing = jnp.where(mem.phase_steps % 2 == 0, -1.0, 1.0) * mem.pivot_dir
    wiggle_size = jnp.deg2rad(cfg.wiggle_deg) * jnp.where(mem.pivot_axis == 0, 0.25, 1.0)
    wiggle_rot = aim_rot + swing * wiggle_size * axis_vec
    wiggle_ok = square(cfg, cues, aim_pos, aim_rot, slack_deg=cfg.wiggle_deg)
    wiggle_push = jnp.where(wiggle_ok, 0.5 * cfg.push_step, hold)
    wiggle_act = servo(cfg, geom, cues, wiggle_push, wiggle_rot, aim_pos)
    return jnp.stack([align_act, insert_act, seat_act, retract_act, pivot_act, wiggle_act])


def expert_policy(
    cfg: InstallerConfig,
    geom: Geometry,
    cues: Cues,
    key: jax.Array,
    mem: ExpertMemory,
    allow_insert: jax.Array | bool = True,
) -> tuple[jax.Array, ExpertMemory]:
    """One decision of the expert for one world: action (7,) and the next memory.

    allow_insert=False keeps it squared up at the standoff instead of pushing in (the control
    sharing installer hands such a panel back to the agent)."""
    depth = cues.depth(geom)
    full = geom.full_depth
    contact = P.in_contact(cfg, cues)
    phase, steps = mem.phase, mem.phase_steps

    # progress bookkeeping of the current push (insert/seat/wiggle)
    # the reference moves only when progress is counted, so 0.5 mm gained over several steps
    # is progress too (not only 0.5 mm within one step)
    gained = depth > mem.best_depth + PROGRESS
    best_depth = jnp.where(gained, depth, mem.best_depth)
    since = jnp.where(gained, 0, mem.since_progress + 1)
    short = depth < full - 1e-3
    # stalled against the buck, or stuck without pushing (off square and not coming back, e.g.
    # an edge hooked on the jamb lip with hardly any force): back off either way
    stalled = (
        ((since >= cfg.expert_stall_steps) & contact) | (since >= cfg.expert_stuck_steps)
    ) & short

    # the foremost corner, not the face centre, must stop short of the buck
    lead = perception.leading_depth(geom, cues)

    # ---- transitions (decided on the current observation, then acted on)
    start_insert = ready_to_insert(cfg, geom, cues, mem) & allow_insert
    to_seat = (phase == INSERT) & (depth > full - cfg.seat_zone)
    bounced = (phase == SEAT) & (depth < full - 2 * cfg.seat_zone)
    believed_overlap = perception.clearance_overlap(
        geom, cues.pos_err - mem.aim_pos, cues.rot_err - mem.aim_rot
    )
    # knocked off square before entry: the panel hit the buck within the step (the end-of-step
    # force may already be back to 0), so it is as good as a touch
    knocked = (phase == INSERT) & (depth < 0) & (believed_overlap > cfg.entry_tolerance)
    # touching the buck before the panel is in (a corner on the buck face, an edge on the jamb
    # lip) means the panel is not square: recover at once, as a stall would
    touched_early = contact & (depth < cfg.entered_depth)
    pushing = (phase == INSERT) | (phase == SEAT) | (phase == WIGGLE)
    start_recovery = pushing & (stalled | touched_early | knocked)
    retracted = (phase == RETRACT) & ((lead < mem.retract_to + 1e-3) | (steps >= RETRACT_STEPS))
    pivoted = (phase == PIVOT) & (steps >= cfg.pivot_steps)
    wiggled = (phase == WIGGLE) & (steps >= cfg.wiggle_steps)
    exhausted = mem.recoveries >= cfg.max_recoveries

    # the side of a new recovery: left or right with equal odds (key is this decision's own)
    new_dir = jnp.where(jax.random.bernoulli(key), 1.0, -1.0)
    new_axis = wedge_axis(cues)

    nxt = phase
    nxt = jnp.where(start_insert, INSERT, nxt)
    nxt = jnp.where(to_seat, SEAT, nxt)
    nxt = jnp.where(bounced, INSERT, nxt)
    nxt = jnp.where(start_recovery, RETRACT, nxt)
    # after too many recoveries the retraction backs out fully and the panel is squared again
    nxt = jnp.where(retracted, jnp.where(exhausted, ALIGN, PIVOT), nxt)
    nxt = jnp.where(pivoted, WIGGLE, nxt)
    nxt = jnp.where(wiggled, INSERT, nxt)
    changed = nxt != phase
    new_push = changed & ((nxt == INSERT) | (nxt == WIGGLE))
    # retraction targets the foremost corner, so a tilted panel clears the buck face
    retract_to = jnp.where(
        exhausted, -cfg.standoff, jnp.maximum(lead - cfg.retract_distance, -cfg.standoff)
    )
    mem = ExpertMemory(
        phase=nxt.astype(jnp.int32),
        phase_steps=jnp.where(changed, 0, steps + 1).astype(jnp.int32),
        best_depth=jnp.where(new_push | start_recovery, depth, best_depth).astype(jnp.float32),
        since_progress=jnp.where(new_push | start_recovery, 0, since).astype(jnp.int32),
        pivot_dir=jnp.where(start_recovery, new_dir, mem.pivot_dir),
        pivot_axis=jnp.where(start_recovery, new_axis, mem.pivot_axis).astype(jnp.int32),
        retract_to=jnp.where(start_recovery, retract_to, mem.retract_to).astype(jnp.float32),
        recoveries=(mem.recoveries + start_recovery.astype(jnp.int32)).astype(jnp.int32),
        aim_pos=jnp.where(start_recovery, cfg.aim_decay, 1.0) * mem.aim_pos,
        aim_rot=jnp.where(start_recovery, cfg.aim_decay, 1.0) * mem.aim_rot,
    )

    # ---- act in the (new) phase
    action = _phase_actions(cfg, geom, cues, mem, contact)[mem.phase]
    action = jnp.where(cues.suction > 0.5, action, regrip_action(geom, cues))
    return action, mem


def expert_action(
    installer: Installer, state: State, key: jax.Array, mem: ExpertMemory
) -> tuple[jax.Array, ExpertMemory]:
    """The expert's action (7,) for one env state, and its next memory. Pure; vmap over worlds."""
    return expert_policy(installer.cfg, installer.geom, installer.observe(state), key, mem)


def force_recovery(
    cfg: InstallerConfig, geom: Geometry, cues: Cues, key: jax.Array, mem: ExpertMemory
) -> ExpertMemory:
    """Puts the expert into a recovery (the watcher saw a stall/wedge): retract, pivot to a
    random side, wiggle, push on. Outside the opening it squares the panel up again instead."""
    depth = cues.depth(geom)
    lead = perception.leading_depth(geom, cues)
    inside = depth > 0.0
    return mem.replace(
        phase=jnp.where(inside, RETRACT, ALIGN).astype(jnp.int32),
        phase_steps=jnp.zeros((), jnp.int32),
        best_depth=depth.astype(jnp.float32),
        since_progress=jnp.zeros((), jnp.int32),
        pivot_dir=jnp.where(jax.random.bernoulli(key), 1.0, -1.0),
        pivot_axis=wedge_axis(cues),
        retract_to=jnp.maximum(lead - cfg.retract_distance, -cfg.standoff).astype(jnp.float32),
        recoveries=(mem.recoveries + inside.astype(jnp.int32)).astype(jnp.int32),
        aim_pos=cfg.aim_decay * mem.aim_pos,
        aim_rot=cfg.aim_decay * mem.aim_rot,
    )
