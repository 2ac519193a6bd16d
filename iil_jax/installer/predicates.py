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
class InstallerConfig:
    """Thresholds of the scripted installer: predicates, hazards, takeover and the expert's moves.

    Lengths in m, angles in degrees, forces in N, durations in control steps (0.1 s each).
    """

    # --- predicates (what makes the installer take over)
    contact_force: float = 5.0  # N summed over the buck surfaces above which the panel is "in
    # contact": above solver noise (< 1 N), well below the ~50 N a pushing expert presses with
    entry_tolerance: float = 0.0003  # m of corner overhang tolerated at the buck face (the
    # clearance-loss funnel, and the expert's own "knocked off square" test): ~0.3 mm beyond the
    # 1 mm per-side gap laterally
    funnel_slope: float = 2.0  # extra corner overhang tolerated per m the corner still has to
    # travel to the buck face: one step moves it up to 25 mm closer while translating 25 mm and
    # turning 5 deg (22 mm of corner sweep), so ~2 mm of overhang can go per mm of approach
    misfit_tolerance: float = 0.0003  # m of misfit (corner overhang if slid in the rest of the
    # way) tolerated once the panel is inside the opening
    lookahead_s: float = 0.1  # s ahead at the current approach speed where the funnel is read:
    # a panel driven at the buck is judged by where it is about to be (one control step)
    approach_speed: float = 0.08  # m/s along the insertion axis from which a panel that does
    # not fit is being forced (a person sees it driven at the jamb); slower, it is not yet a
    # clearance loss (0: any speed). The human-aim demonstrator pushes at <= 0.06 m/s and
    # recovers from every skewed entry on its own (experiments/RESULTS.md, eval_predicates)
    stall_window: int = 30  # steps (3 s) over which insertion must progress while in contact:
    # a person calls a push stuck after seconds, not one; a trained agent's slow, careful
    # insertions press for 1-2 s with little gain and seat unaided (RESULTS.md, eval_predicates)
    stall_progress: float = 0.002  # m of depth gained over the window that counts as progress
    idle_window: int = 100  # steps (10 s) without a new `stall_progress` of depth, in contact
    # or not, after which the insertion counts as stalled too (0: off): a hesitating or
    # wandering pilot (it still catches every failed episode of the noisy:0.08 pilot; the
    # demonstrator's episodes last 3.6-7.3 s)
    seated_tolerance: float = 0.002  # m short of full depth that counts as seated (no stall)
    wedge_force: float = 40.0  # N on the jamb pair (left+right or head+sill) that counts as
    # loaded for the excess-wedge hazard
    wedge_alarm_force: float = 100.0  # N on a jamb pair from which a tilted or one-sided panel
    # is a wedge the installer steps in for (asymmetric_wedge); the demonstrator binds with
    # 40-130 N at 1-3 deg and backs off by itself, so 40 N fired on it
    wedge_imbalance: float = 0.6  # |F_a - F_b| / (F_a + F_b) of a loaded pair: one-sided binding
    wedge_angle_deg: float = 1.5  # tilt inside the opening (yaw/pitch, or 1/4 of it in roll) that
    # turns a loaded pair into a wedge; below ~2 deg a pushed panel self-aligns
    slip_warn: float = 0.0025  # m of panel slip on the cup: half the env's loss limit (5 mm)
    slip_warn_deg: float = 2.5  # deg of panel slip on the cup: half the env's loss limit (5 deg)
    entered_depth: float = 0.005  # m of depth beyond which the panel counts as entered
    max_reinsertions: int = 4  # re-entries (after backing out) in one episode before takeover
    # (at 3, 8 of 10 firings on a trained agent were on episodes it then seated cleanly)
    # --- hazards (what would damage panel, buck or cup)
    damage_force: float = 300.0  # N on any buck surface: twice what a full 25 mm OSC push
    # presses with (~150 N); careful insertions stay below ~100 N (expert, measured)
    damage_wedge_deg: float = 4.0  # deg of tilt while loaded inside the opening
    # --- takeover
    min_takeover_steps: int = 10  # shortest installer segment (1 s): no flicker between pilots
    max_takeover_steps: int = 120  # longest segment (12 s); then control is handed back anyway
    # --- the expert's own motions
    align_gain: float = 0.8  # fraction of the pose error corrected per step (OSC reaches ~70% of
    # a step target within the 0.1 s, the rest carries over as velocity)
    standoff: float = 0.006  # m before entry where the aligned panel pauses
    align_lateral: float = 0.0003  # m lateral error accepted before entry
    align_roll_deg: float = 0.12  # deg about the insertion axis accepted before entry
    align_tilt_deg: float = 0.4  # deg of yaw/pitch accepted before entry
    align_speed: float = 0.01  # m/s panel speed accepted before entry
    push_step: float = 0.008  # m of commanded advance per step while inserting (~50 N in contact)
    push_lateral: float = 0.0006  # m of lateral error (from the aim) beyond which it stops pushing
    push_tilt_deg: float = 1.0  # deg of tilt (roll weighted 4x, see tilt_deg) beyond which it stops
    seat_preload: float = 0.001  # m commanded beyond the stop while seating
    seat_zone: float = 0.004  # m short of full depth where pushing turns into seating
    expert_stall_steps: int = 4  # steps without 0.5 mm progress in contact before recovering
    expert_stuck_steps: int = 10  # steps without progress (contact or not) before recovering
    retract_distance: float = 0.012  # m of partial retraction
    pivot_deg: float = 1.5  # deg of the pivot away from the wedged pose (left or right)
    pivot_steps: int = 3  # steps spent swinging to the pivot side (reaches ~90% of it)
    wiggle_deg: float = 0.6  # deg amplitude of the wiggle while pushing on
    wiggle_steps: int = 6  # steps of rocking (+-wiggle_deg, alternating) while pushing on
    max_recoveries: int = 6  # after this many, back out fully and align again
    # --- the expert's aim: a per-episode error in what it believes is "square and centred",
    # ~U[-x, x] per axis, drawn at reset. 0 = a perfect installer (which never jams, measured);
    # HUMAN_AIM below is a human's, so demonstrations contain jams and recoveries.
    aim_lateral: float = 0.0  # m, y and z
    aim_roll_deg: float = 0.0  # about the insertion axis
    aim_tilt_deg: float = 0.0  # yaw and pitch
    aim_decay: float = 0.3  # factor on the aim error after each recovery: having felt the jam, the
    # installer squares the panel up more carefully

    def validate(self) -> None:
        """Raises ValueError naming `installer.<key>` for the first invalid field."""
        positive = (
            "contact_force",
            "entry_tolerance",
            "misfit_tolerance",
            "stall_progress",
            "seated_tolerance",
            "wedge_force",
            "wedge_alarm_force",
            "wedge_angle_deg",
            "slip_warn",
            "slip_warn_deg",
            "entered_depth",
            "damage_force",
            "damage_wedge_deg",
            "align_gain",
            "standoff",
            "align_lateral",
            "align_roll_deg",
            "align_tilt_deg",
            "align_speed",
            "push_step",
            "push_lateral",
            "push_tilt_deg",
            "seat_zone",
            "retract_distance",
        )
        for key in positive:
            if not getattr(self, key) > 0:
                raise ValueError(f"installer.{key} must be > 0, got {getattr(self, key)!r}")
        non_negative = (
            "funnel_slope",
            "lookahead_s",
            "approach_speed",
            "seat_preload",
            "pivot_deg",
            "wiggle_deg",
            "aim_lateral",
            "aim_roll_deg",
            "aim_tilt_deg",
        )
        for key in non_negative:
            if getattr(self, key) < 0:
                raise ValueError(f"installer.{key} must be >= 0, got {getattr(self, key)!r}")
        counts = {
            "stall_window": 2,
            "idle_window": 0,
            "max_reinsertions": 1,
            "min_takeover_steps": 1,
            "max_takeover_steps": 1,
            "expert_stall_steps": 1,
            "expert_stuck_steps": 1,
            "pivot_steps": 1,
            "wiggle_steps": 0,
            "max_recoveries": 1,
        }
        for key, low in counts.items():
            value = getattr(self, key)
            if not isinstance(value, int) or value < low:
                raise ValueError(f"installer.{key} must be an int >= {low}, got {value!r}")
        if not 0 < self.wedge_imbalance < 1:
            raise ValueError(
                f"installer.wedge_imbalance must be in (0, 1), got {self.wedge_imbalance!r}"
            )
        if not 0 < self.align_gain <= 1.5:
            raise ValueError(f"installer.align_gain must be in (0, 1.5], got {self.align_gain!r}")
        if not 0 <= self.aim_decay <= 1:
            raise ValueError(f"installer.aim_decay must be in [0, 1], got {self.aim_decay!r}")
        if self.max_takeover_steps < self.min_takeover_steps:
            raise ValueError("installer.max_takeover_steps must be >= installer.min_takeover_steps")
        if self.damage_force <= self.wedge_force:
            raise ValueError("installer.damage_force must exceed installer.wedge_force")


# A human installer's aim (overrides of InstallerConfig), used for demonstrations: squaring a
# 0.5 m panel by eye to ~1 mm and a few degrees, as in the paper's teleoperated demos.
HUMAN_AIM = {"aim_lateral": 0.0015, "aim_roll_deg": 0.8, "aim_tilt_deg": 3.0}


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


# its name from when the privileged vector was the 'state' observation
cues_from_state_obs = cues_from_privileged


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
