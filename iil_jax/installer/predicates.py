"""What the installer watches for: the five takeover predicates and the hazard events.

Everything here is a pure function of small arrays, so it vmaps over worlds and is cheap to test
on hand-made states. The flow per control step is

    cues = perception.observe(state)                 # (from state.info['privileged'])
    fired = evaluate(cfg, geom, cues, memory)        # dict of bool predicates
    memory = update_memory(cfg, geom, memory, cues)  # after the step: carried history

Geometry of "clearance" (see `perception.clearance_overlap`, `clearance_excess`): the seated
panel spans (t/2, w/2, w/2) about the seat along (x = insertion axis, y, z); the opening admits
|y|, |z| <= a = w/2 + c/2 (c = 2 mm total clearance). A panel whose pose is (lateral offset,
rotation) needs, to slide in fully, its eight corners inside |y|, |z| <= a; the excess is the
overlap. A corner still short of the buck face can be corrected on the way, so the overhang
admitted for it grows with its distance to the face (a funnel); clearance is lost when some
corner exceeds its admission.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from iil_jax.installer.config import InstallerConfig
from iil_jax.installer.perception import (
    HEAD,
    LEFT,
    RIGHT,
    SILL,
    Cues,
    Geometry,
    clearance_overlap,
    panel_corners,
    tilt_deg,
)

PREDICATES = (
    "clearance_loss",
    "stall",
    "asymmetric_wedge",
    "unstable_suction",
    "repeated_reinsertion",
)
HAZARDS = ("excess_force", "excess_wedge", "suction_lost")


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
