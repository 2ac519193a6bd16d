"""The installer's thresholds: one frozen config for its predicates, hazards, takeovers and
moves (the ``installer`` section of a run's config), and the aim of a person (`HUMAN_AIM`)."""

from __future__ import annotations

import dataclasses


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
