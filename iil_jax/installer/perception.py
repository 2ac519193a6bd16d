"""What the installer perceives: the scene's static `Geometry` and, per control step, the
`Cues` a person next to the cell judges (the panel's pose relative to the opening, how it moves,
whether it slides on the cup, which jamb it presses on), with the geometry they are judged by.

The cues are decoded from the env's privileged vector (`state.info['privileged']`, in every obs
mode: the policy may see much less), in SI units. The README's "The installer" section lists, per
cue, the simulator quantity that stands in for what the person sees.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from iil_jax.envs import osc
from iil_jax.envs.config import PRIVILEGED_DIM, PROPRIO_DIM
from iil_jax.envs.window_insertion import State, WindowInsertionEnv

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


def tilt_deg(rot_err: jax.Array) -> jax.Array:
    """Effective misalignment (deg) for jamming: yaw/pitch, with roll weighted 4x since the 0.5 m
    panel's corners sweep 0.25 m * roll against a 1 mm per-side gap, vs 0.06 m * yaw."""
    return jnp.rad2deg(
        jnp.maximum(4.0 * jnp.abs(rot_err[..., 0]), jnp.abs(rot_err[..., 1:]).max(-1))
    )
