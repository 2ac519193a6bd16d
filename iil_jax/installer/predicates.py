"""What the installer watches: task cues, the five takeover predicates and the hazard events.

Everything here is a pure function of small arrays, so it vmaps over worlds and is cheap to test
on hand-made states. The flow per control step is

    cues = observe(state)                            # (from state.info['privileged'])
    fired = evaluate(cfg, geom, cues, memory)        # dict of bool predicates
    memory = update_memory(cfg, geom, memory, cues)  # after the step: carried history

Cues are what a human installer sees standing next to the cell (the panel's pose relative to the
opening, how it moves, whether it slides on the cup, which jamb it presses on); they are the
env's privileged vector (`state.info['privileged']`, in every obs mode: the policy may see much
less), decoded to SI units.

Geometry of "clearance" (see `clearance_overlap`, `clearance_excess`): the seated panel spans
(t/2, w/2, w/2) about the seat along (x = insertion axis, y, z); the opening admits |y|, |z| <= a =
w/2 + c/2 (c = 2 mm total clearance). A panel whose pose is (lateral offset, rotation) needs, to
slide in fully, its eight corners inside |y|, |z| <= a; the excess is the overlap. A corner still
short of the buck face can be corrected on the way, so the overhang admitted for it grows with
its distance to the face (a funnel); clearance is lost when some corner exceeds its admission.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from iil_jax.envs import osc
from iil_jax.envs.window_insertion import (
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    State,
    WindowInsertionEnv,
)
from iil_jax.installer.config import InstallerConfig

PREDICATES = (
    "clearance_loss",
    "stall",
    "asymmetric_wedge",
    "unstable_suction",
    "repeated_reinsertion",
)
HAZARDS = ("excess_force", "excess_wedge", "suction_lost")
# buck surfaces, in the env's order (scene.BUCK_SURFACES)
LEFT, RIGHT, HEAD, SILL, STOP = range(5)


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Static facts of the scene the installer reasons with (host floats, not traced)."""

    seat_pos: tuple[float, float, float]  # panel centre when seated, world (m)
    half_thickness: float  # panel t / 2 (m)
    half_width: float  # panel w / 2 (m), square panel
    opening_half: float  # a = w / 2 + c / 2 (m)
    grasp_offset: float  # panel centre from the suction face along the tool axis (m)
    max_delta_pos: float  # m per unit action
    max_delta_rot: float  # rad per unit action
    control_dt: float  # s per control step

    @classmethod
    def from_env(cls, env: WindowInsertionEnv) -> Geometry:
        info, cfg = env.info, env.cfg
        # the installer's frame assumes the env's: insertion along world +x
        assert np.allclose(info.insertion_axis, [1.0, 0.0, 0.0])
        half = np.asarray(info.panel_half_size, float)
        assert np.isclose(half[0], half[1]), "square panel assumed"
        return cls(
            seat_pos=tuple(float(v) for v in info.seat_pos),
            half_thickness=float(half[2]),
            half_width=float(half[0]),
            opening_half=float(info.opening_half),
            grasp_offset=float(info.grasp_offset),
            max_delta_pos=float(cfg.max_delta_pos),
            max_delta_rot=float(np.deg2rad(cfg.max_delta_rot_deg)),
            control_dt=float(cfg.control_dt),
        )

    @property
    def full_depth(self) -> float:
        """Insertion depth of the seated panel (m): its thickness."""
        return 2.0 * self.half_thickness


@struct.dataclass
class Cues:
    """Observable task state of one world (SI units, world frame; leading batch dims allowed).

    tcp_pos (3,) suction-face position; suction () 1.0 while the cup holds; pos_err (3,) panel
    centre minus seat; rot_err (3,) rotation vector of panel orientation relative to the seat
    (rad; x roll, y pitch, z yaw); lin_vel, ang_vel (3,) panel velocities; slip (3,) m and
    slip_rot (3,) rad of the panel relative to its spot on the cup; surface_force (5,) normal force
    on left, right, head, sill, stop (N).
    """

    tcp_pos: jax.Array
    suction: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array
    lin_vel: jax.Array
    ang_vel: jax.Array
    slip: jax.Array
    slip_rot: jax.Array
    surface_force: jax.Array

    def depth(self, geom: Geometry) -> jax.Array:
        """Insertion depth (m): 0 when the leading face reaches the buck, t when seated."""
        return geom.full_depth + self.pos_err[..., 0]


def cues_from_privileged(x: jax.Array) -> Cues:
    """Decodes the env's privileged vector (..., PRIVILEGED_DIM) (layout: WindowInsertionEnv
    ._observe): `state.info['privileged']`, and the observation of obs_mode='privileged'."""
    p = PROPRIO_DIM
    deg5 = jnp.deg2rad(5.0)
    return Cues(
        tcp_pos=x[..., 14:17],
        suction=x[..., 17],
        pos_err=x[..., p : p + 3] / 100.0,
        rot_err=x[..., p + 3 : p + 6] * deg5,
        lin_vel=x[..., p + 6 : p + 9],
        ang_vel=x[..., p + 9 : p + 12],
        slip=x[..., p + 12 : p + 15] / 100.0,
        slip_rot=x[..., p + 15 : p + 18] * deg5,
        surface_force=10.0 * jnp.expm1(x[..., p + 18 : PRIVILEGED_DIM]),
    )


def privileged_vector(state: State) -> jax.Array:
    """The privileged vector (..., PRIVILEGED_DIM) of a state (single or batched)."""
    if "privileged" not in state.info:
        raise KeyError(
            "state.info has no 'privileged' vector (WindowInsertionEnv.reset/step put it there)"
        )
    return state.info["privileged"]


def observe(state: State) -> Cues:
    """Cues of one world or of a batch (leaves ``(B, ...)``), from the privileged vector the env
    keeps in `state.info`: any obs mode, any MJX impl, no per-world physics (so it works under
    Warp's shared buffers too)."""
    return cues_from_privileged(privileged_vector(state))


# ----------------------------------------------------------------------------- geometry


_CORNER_SIGNS = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T  # (8, 3)


def panel_corners(geom: Geometry, pos_err: jax.Array, rot_err: jax.Array) -> jax.Array:
    """The panel's 8 corners (8, 3) relative to the seated panel centre, world axes."""
    rot = osc.quat_to_mat(osc.quat_from_rotvec(rot_err))
    half = jnp.array([geom.half_thickness, geom.half_width, geom.half_width])
    return (jnp.asarray(_CORNER_SIGNS) * half) @ rot.T + pos_err


def clearance_overlap(geom: Geometry, pos_err: jax.Array, rot_err: jax.Array) -> jax.Array:
    """How far (m) the panel's corners would stick out of the opening if slid in along x from
    this pose: max over the 8 corners of |y| - a and |z| - a. <= 0: it fits. Shapes (3,) -> ()."""
    corners = panel_corners(geom, pos_err, rot_err)
    return jnp.max(jnp.abs(corners[:, 1:])) - geom.opening_half


def leading_depth(geom: Geometry, cues: Cues) -> jax.Array:
    """Depth (m) of the panel's foremost corner: a tilted panel reaches the buck before its face
    centre does (0.25 m * sin 5 deg = 22 mm sooner)."""
    corners = panel_corners(geom, cues.pos_err, cues.rot_err)
    return jnp.max(corners[:, 0]) + geom.half_thickness


def clearance_excess(cfg: InstallerConfig, geom: Geometry, cues: Cues) -> jax.Array:
    """How far (m) the worst corner overhangs the opening's footprint beyond what is admissible
    where it will be `lookahead_s` ahead at its current approach speed: the entry tolerance,
    plus `funnel_slope` x its distance still to travel to the buck face then (what an installer
    can still correct on the way; a panel coming in fast has less of it). > 0: clearance is
    lost. ()"""
    corners = panel_corners(geom, cues.pos_err, cues.rot_err)
    overhang = jnp.max(jnp.abs(corners[:, 1:]), axis=1) - geom.opening_half  # (8,)
    ahead = jnp.maximum(cues.lin_vel[..., 0], 0.0) * cfg.lookahead_s
    corner_depth = corners[:, 0] + geom.half_thickness + ahead  # 0 at the buck face, t seated
    admissible = cfg.entry_tolerance + cfg.funnel_slope * jnp.maximum(0.0, -corner_depth)
    return jnp.max(overhang - admissible)


def tilt_deg(rot_err: jax.Array) -> jax.Array:
    """Effective misalignment (deg) for jamming: yaw/pitch, with roll weighted 4x since the 0.5 m
    panel's corners sweep 0.25 m * roll against a 1 mm per-side gap, vs 0.06 m * yaw."""
    return jnp.rad2deg(
        jnp.maximum(4.0 * jnp.abs(rot_err[..., 0]), jnp.abs(rot_err[..., 1:]).max(-1))
    )


def in_contact(cfg: InstallerConfig, cues: Cues) -> jax.Array:
    return jnp.sum(cues.surface_force, axis=-1) > cfg.contact_force


# ----------------------------------------------------------------------------- memory


@struct.dataclass
class WatchMemory:
    """The watcher's carried history for one world.

    depth_hist (W,) depth at the last W steps (ring, newest at `head - 1`); contact_hist (W,)
    in-contact flags; count () steps recorded this episode; head () next ring slot; entered ()
    panel currently inside the opening; entries () times it entered this episode (or since the
    installer last handed back); attached () suction state at the last step (suction-lost hazard);
    best_depth () deepest depth reached, counted in steps of `stall_progress`; idle () steps
    since it last grew (the idle stall).
    """

    depth_hist: jax.Array
    contact_hist: jax.Array
    count: jax.Array
    head: jax.Array
    entered: jax.Array
    entries: jax.Array
    attached: jax.Array
    best_depth: jax.Array
    idle: jax.Array


def init_memory(cfg: InstallerConfig, geom: Geometry, cues: Cues) -> WatchMemory:
    """Memory at the start of an episode (unbatched cues), with the first observation recorded.

    Contact at reset is ignored: the first physics step settles any initial solver transient."""
    w = cfg.stall_window
    mem = WatchMemory(
        depth_hist=jnp.zeros((w,), jnp.float32),
        contact_hist=jnp.zeros((w,), bool),
        count=jnp.zeros((), jnp.int32),
        head=jnp.zeros((), jnp.int32),
        entered=jnp.zeros((), bool),
        entries=jnp.zeros((), jnp.int32),
        attached=cues.suction > 0.5,
        best_depth=cues.depth(geom).astype(jnp.float32),
        idle=-jnp.ones((), jnp.int32),  # the first record below makes it 0
    )
    return _record(cfg, geom, mem, cues, contact=jnp.zeros((), bool))


def _record(cfg, geom, mem: WatchMemory, cues: Cues, contact) -> WatchMemory:
    depth = cues.depth(geom)
    entered_now = depth > cfg.entered_depth
    entry = entered_now & ~mem.entered
    gained = depth >= mem.best_depth + cfg.stall_progress
    return mem.replace(
        best_depth=jnp.where(gained, depth, mem.best_depth),
        idle=jnp.where(gained, 0, mem.idle + 1),
        depth_hist=mem.depth_hist.at[mem.head].set(depth),
        contact_hist=mem.contact_hist.at[mem.head].set(contact),
        count=mem.count + 1,
        head=(mem.head + 1) % cfg.stall_window,
        entered=entered_now,
        entries=mem.entries + entry.astype(jnp.int32),
        attached=cues.suction > 0.5,
    )


def update_memory(
    cfg: InstallerConfig, geom: Geometry, mem: WatchMemory, cues: Cues
) -> WatchMemory:
    """Records the observation after a control step (unbatched)."""
    return _record(cfg, geom, mem, cues, in_contact(cfg, cues))


# ----------------------------------------------------------------------------- predicates


def clearance_loss(cfg: InstallerConfig, geom: Geometry, cues: Cues) -> jax.Array:
    """A panel driven in at `approach_speed` or faster whose pose the remaining clearance does
    not admit: before entry, a corner overhangs the opening more than its remaining approach can
    correct (`clearance_excess`); once inside, the pose would not fit the rest of the way in
    (`clearance_overlap` beyond `misfit_tolerance`). A slow, careful push of a slightly skewed
    panel is left alone: it jams softly and can be backed off (measured: the human-aim
    demonstrator recovers from every such jam on its own)."""
    depth = cues.depth(geom)
    seated = depth > geom.full_depth - cfg.seated_tolerance
    misfit = clearance_overlap(geom, cues.pos_err, cues.rot_err) > cfg.misfit_tolerance
    approach = clearance_excess(cfg, geom, cues) > 0.0
    forced = (cfg.approach_speed <= 0.0) | (cues.lin_vel[..., 0] >= cfg.approach_speed)
    return jnp.where(depth > 0.0, misfit, approach) & forced & ~seated


def stall(cfg: InstallerConfig, geom: Geometry, cues: Cues, mem: WatchMemory) -> jax.Array:
    """Not seated, and either in contact at every step of `stall_window` with less than
    `stall_progress` of depth gained over it (pressed and not going in), or, with `idle_window`,
    no new depth of `stall_progress` for that many steps, in contact or not (hesitating).
    `mem` must already hold the current observation (`update_memory`)."""
    w = cfg.stall_window
    oldest = mem.depth_hist[mem.head % w]  # the slot about to be overwritten: W - 1 steps ago
    depth = cues.depth(geom)
    full = mem.count >= w
    progress = depth - oldest
    seated = depth > geom.full_depth - cfg.seated_tolerance
    pressed = full & jnp.all(mem.contact_hist) & (progress < cfg.stall_progress)
    idle = (cfg.idle_window > 0) & (mem.idle >= cfg.idle_window)
    return (pressed | idle) & ~seated


def asymmetric_wedge(cfg: InstallerConfig, geom: Geometry, cues: Cues) -> jax.Array:
    """Inside the opening with a loaded jamb pair that is either tilted beyond the wedge angle or
    pressed on one side only while tilted (the panel binds diagonally)."""
    f = cues.surface_force
    pair = jnp.stack([f[..., LEFT] + f[..., RIGHT], f[..., HEAD] + f[..., SILL]], -1)
    diff = jnp.stack([f[..., LEFT] - f[..., RIGHT], f[..., HEAD] - f[..., SILL]], -1)
    imbalance = jnp.abs(diff) / jnp.maximum(pair, 1e-6)
    loaded = pair > cfg.wedge_alarm_force
    tilt = tilt_deg(cues.rot_err)
    depth = cues.depth(geom)
    inside = (depth > 0.0) & (depth < geom.full_depth - cfg.seated_tolerance)
    one_sided = loaded & (imbalance > cfg.wedge_imbalance) & (tilt > 0.5 * cfg.wedge_angle_deg)
    tilted = loaded & (tilt > cfg.wedge_angle_deg)
    return inside & jnp.any(one_sided | tilted, axis=-1)


def unstable_suction(cfg: InstallerConfig, cues: Cues) -> jax.Array:
    """The panel slides or turns on the cup beyond the warning level, or the cup let go."""
    slip = jnp.linalg.norm(cues.slip, axis=-1)
    slip_rot = jnp.rad2deg(jnp.linalg.norm(cues.slip_rot, axis=-1))
    return (slip > cfg.slip_warn) | (slip_rot > cfg.slip_warn_deg) | (cues.suction < 0.5)


def repeated_reinsertion(cfg: InstallerConfig, mem: WatchMemory) -> jax.Array:
    """The panel backed out and re-entered `max_reinsertions` times this episode."""
    return mem.entries - 1 >= cfg.max_reinsertions


def evaluate(cfg: InstallerConfig, geom: Geometry, cues: Cues, mem: WatchMemory) -> dict:
    """All predicates of one world: {name: bool ()} in the order of PREDICATES."""
    return {
        "clearance_loss": clearance_loss(cfg, geom, cues),
        "stall": stall(cfg, geom, cues, mem),
        "asymmetric_wedge": asymmetric_wedge(cfg, geom, cues),
        "unstable_suction": unstable_suction(cfg, cues),
        "repeated_reinsertion": repeated_reinsertion(cfg, mem),
    }


def hazards(
    cfg: InstallerConfig, metrics: dict[str, jax.Array], was_attached: jax.Array
) -> dict[str, jax.Array]:
    """Damage events of a step, from the env's metrics of that step (which describe the ended
    step even across an auto-reset, in every obs mode): {name: bool} in the order of HAZARDS.

    excess_force: a buck surface pushed beyond `damage_force`; excess_wedge: inside the opening,
    loaded beyond `wedge_force` and misaligned beyond `damage_wedge_deg`; suction_lost: the cup
    held the panel before the step (`was_attached`) and does not after it, whether the policy
    let go (g <= 0) or the panel tore off (slip beyond the env's limit): either drops it."""
    force = metrics["env/max_contact_force"]
    inside = metrics["env/insertion_depth"] > 0.0
    tilted = metrics["env/angular_error_deg"] > cfg.damage_wedge_deg
    return {
        "excess_force": force > cfg.damage_force,
        "excess_wedge": inside & (force > cfg.wedge_force) & tilted,
        "suction_lost": was_attached & (metrics["env/suction_on"] < 0.5),
    }
