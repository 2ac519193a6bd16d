"""The task's configuration: observation layout constants, `EnvConfig` (every default the
paper's) and `InitialCondition`, a pinned start. Host-side only: nothing here is traced."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from iil_jax.envs import osc, scene

ACTION_DIM = 7
PROPRIO_DIM = 18  # q (7), qdot (7), suction-face position (3), suction state g (1)
# state mode: proprio, the estimated panel pose error to the seat (6), the flange wrench (6)
STATE_DIM = PROPRIO_DIM + 6 + 6
# privileged vector: proprio, exact pose error (6), panel velocities (6), slip on the cup (6),
# normal force per buck surface (5). Always in State.info["privileged"] (what the installer sees);
# the policy's observation only in privileged mode
PRIVILEGED_DIM = PROPRIO_DIM + 12 + 6 + len(scene.BUCK_SURFACES)
IMAGE_SHAPE = (128, 128, 3)  # wrist and side cameras, uint8 (pixels mode)
CAMERAS = ("wrist", "side")  # obs keys of the pixels mode, named after the model's cameras
# pixels: the paper's observation. state: what the robot could sense, standing in for pixels at
# low cost. privileged: exact task state and per-surface forces, an ablation only. proprio: 18-D.
OBS_MODES = ("state", "privileged", "proprio", "pixels")
WRENCH_FORCE_SCALE = 10.0  # N: state-mode force features are sign(F) log1p(|F| / this)
WRENCH_TORQUE_SCALE = 1.0  # N m: and torque features sign(T) log1p(|T| / this)
IMPLS = ("jax", "warp")
BATCH_MODES = ("auto", "vmap", "map")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The task. Every default is the paper's (Table 1, Sec. 3.1) unless its comment says why."""

    scene: scene.SceneConfig = dataclasses.field(default_factory=scene.SceneConfig)
    osc: osc.OSCConfig = dataclasses.field(default_factory=osc.OSCConfig)
    impl: str = "jax"  # MJX implementation: "jax" (everywhere) or "warp" (NVIDIA GPU, faster)
    batch_mode: str = "auto"  # how worlds are batched: vmap on GPU, lax.map on CPU (measured:
    # vmapped MJX on XLA:CPU is ~80x slower than mapping single worlds)
    # "state": proprio, the panel pose as a vision system would estimate it (noisy) and the
    # flange wrench from joint-torque sensing; "privileged": exact task state and per-surface
    # forces (ablation); "proprio": 18-D only; "pixels": proprio and the two cameras (the paper's)
    obs_mode: str = "state"
    pose_noise_pos: float = 0.0003  # m std per axis, per step, of the state mode's estimate of
    # the panel's position error to the seat (a fiducial-based vision estimate)
    pose_noise_rot_deg: float = 0.2  # deg std per axis, per step, of its rotation-vector error
    num_envs: int = 4  # worlds stepped in lockstep by the batch wrapper
    control_dt: float = 0.1  # 10 Hz policy
    horizon: int = 600  # control steps (60 s)
    max_delta_pos: float = 0.025  # m per control step, per axis
    max_delta_rot_deg: float = 5.0  # deg per control step, per axis
    pos_noise: float = 0.005  # initial panel position offset ~ U[-x, x] per axis (m)
    rot_noise_deg: float = 5.0  # initial rotation offset ~ U[-x, x] per axis (deg)
    friction_low: float = 0.4  # per-surface Coulomb friction ~ U[low, high]
    friction_high: float = 0.8
    success_pos_tol: float = 0.002  # m, panel centre to seat
    success_cos: float = 0.95  # cos of the panel's rotation angle from the seat (18.2 deg)
    success_speed: float = 0.01  # m/s, panel centre
    slip_limit: float = 0.005  # m of cup-panel slip beyond which suction is lost
    slip_limit_rot_deg: float = 5.0  # deg of cup-panel slip beyond which suction is lost
    capture_radius: float = 0.003  # m: a released cup re-grips only this close to its spot
    drop_height: float = 0.1  # m below the seat: the panel has fallen (terminal failure)
    max_qvel: float = 100.0  # rad/s or m/s: beyond this (or non-finite) a world has diverged
    workspace: float = 0.12  # m: targets are kept within this box around the staging pose
    warp_contacts_per_world: int = 40  # impl=warp buffer: up to 8 box-box contacts x 5 surfaces
    # pixels: per-camera fast geom sets (render.py, Culling). Its batch-wide choice is a real
    # branch only where no seed axis is vmapped, so the trainer turns it off for --seeds
    render_cull: bool = True

    @property
    def n_substeps(self) -> int:
        return round(self.control_dt / self.scene.timestep)

    def validate(self) -> None:
        self.scene.validate()
        self.osc.validate()
        choices = {"impl": IMPLS, "batch_mode": BATCH_MODES, "obs_mode": OBS_MODES}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"env.{key}={getattr(self, key)!r}; allowed: {', '.join(allowed)}")
        positive = (
            "num_envs",
            "control_dt",
            "horizon",
            "max_delta_pos",
            "max_delta_rot_deg",
            "success_pos_tol",
            "success_speed",
            "slip_limit",
            "slip_limit_rot_deg",
            "capture_radius",
            "drop_height",
            "max_qvel",
            "workspace",
        )
        for key in positive:
            if not getattr(self, key) > 0:
                raise ValueError(f"env.{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("pos_noise", "rot_noise_deg", "pose_noise_pos", "pose_noise_rot_deg"):
            if getattr(self, key) < 0:
                raise ValueError(f"env.{key} must be >= 0, got {getattr(self, key)!r}")
        if not 0 <= self.friction_low <= self.friction_high:
            raise ValueError("env.friction_low/friction_high: need 0 <= low <= high")
        if not 0 < self.success_cos <= 1:
            raise ValueError(f"env.success_cos must be in (0, 1], got {self.success_cos!r}")
        # the leading corner of a panel turned by the largest yaw and pitch, shifted by the
        # largest offset, must start clear of the buck (a start inside it is a blown-up contact)
        lead = 2 * scene.PANEL_HALF_WIDTH * np.sin(np.deg2rad(self.rot_noise_deg)) + self.pos_noise
        if self.scene.staging_gap <= lead:
            raise ValueError(
                f"env.scene.staging_gap={self.scene.staging_gap!r} must exceed {lead:.4f} m, the "
                "lead of a corner at the largest env.rot_noise_deg/env.pos_noise start"
            )
        ratio = self.control_dt / self.scene.timestep
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError("env.control_dt must be a whole multiple of env.scene.timestep")


@struct.dataclass
class InitialCondition:
    """A pinned start: offsets of the panel from the staging pose, and buck friction.

    pos_offset: (3,) m, world frame; rot_offset_deg: (3,) rotation vector in degrees, world frame,
    about the panel centre (x = insertion axis: roll; z: yaw); friction: (5,) per buck surface, in
    the order of `scene.BUCK_SURFACES`.
    """

    pos_offset: jax.Array
    rot_offset_deg: jax.Array
    friction: jax.Array

    @classmethod
    def make(cls, pos_offset=(0.0, 0.0, 0.0), rot_offset_deg=(0.0, 0.0, 0.0), friction=0.6):
        """From host values; a wrong shape is an error naming the field (not one inside jit)."""
        n = len(scene.BUCK_SURFACES)
        values = {
            "pos_offset": np.asarray(pos_offset, np.float32),
            "rot_offset_deg": np.asarray(rot_offset_deg, np.float32),
            "friction": np.asarray(friction, np.float32),
        }
        for name in ("pos_offset", "rot_offset_deg"):
            if values[name].shape != (3,):
                raise ValueError(f"{name}: expected 3 values, got shape {values[name].shape}")
        if values["friction"].shape not in ((), (n,)):
            raise ValueError(
                f"friction: expected one value or {n} (per buck surface), got shape "
                f"{values['friction'].shape}"
            )
        values["friction"] = np.broadcast_to(values["friction"], (n,))
        return cls(**{k: jnp.asarray(v) for k, v in values.items()})
