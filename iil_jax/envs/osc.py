"""Operational-space control of the iiwa's suction face, in `jax.numpy`.

The controller reads only (qpos, qvel): it recomputes kinematics, the joint-space mass matrix and
the bias forces with MJX's JAX smooth functions on a JAX-impl model. That keeps it exact and
identical whichever MJX implementation steps the physics (`jax` or `warp`), since the Warp data
layout differs (its mass matrix is a sparse CSR vector, for instance).

Torque law (Khatib, dynamically consistent):
    tau = J^T Lambda (Kp e - Kd v) + N^T M (kp_null (q_nom - q) - kd_null qdot) + bias + payload
with Lambda = (J M^-1 J^T)^-1, N = I - J^T Jbar^T, Jbar = M^-1 J^T Lambda, then clipped to the
joint torque limits. Gains are accelerations (1/s^2, 1/s), so the free-space task behaves like a
unit-mass spring-damper whatever the arm's posture.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from iil_jax.envs.scene import SceneInfo

# ----------------------------------------------------------------------------- rotations


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (w, x, y, z) quaternions, (..., 4)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_from_rotvec(v: jax.Array) -> jax.Array:
    """Rotation vector (rad, (..., 3)) to unit quaternion (..., 4)."""
    angle = jnp.linalg.norm(v, axis=-1, keepdims=True)
    safe = jnp.where(angle > 1e-12, angle, 1.0)
    axis = jnp.where(angle > 1e-12, v / safe, 0.0)
    return jnp.concatenate([jnp.cos(angle / 2), axis * jnp.sin(angle / 2)], axis=-1)


def quat_to_rotvec(q: jax.Array) -> jax.Array:
    """Unit quaternion (..., 4) to rotation vector (..., 3), shortest rotation."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    vec = q[..., 1:]
    s = jnp.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    # angle / s -> 2 as s -> 0; the where keeps gradients finite at the identity
    scale = jnp.where(s > 1e-9, angle / jnp.where(s > 1e-9, s, 1.0), 2.0)
    return vec * scale


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Unit quaternion (4,) to rotation matrix (3, 3)."""
    w, x, y, z = q
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def orientation_error(target_quat: jax.Array, quat: jax.Array) -> jax.Array:
    """World-frame rotation vector taking `quat` to `target_quat`, (3,)."""
    return quat_to_rotvec(quat_mul(target_quat, quat_conj(quat)))


# ----------------------------------------------------------------------------- dynamics


@dataclasses.dataclass(frozen=True)
class OSCConfig:
    """Gains of the operational-space controller (accelerations, so posture-independent)."""

    kp_pos: float = 600.0  # 1/s^2: ~3.9 Hz translational bandwidth; with Lambda ~ 10 kg, a 25 mm
    # error (one full action) presses with ~150 N, enough to fight friction, bounded by design
    kp_rot: float = 600.0  # 1/s^2, rotational counterpart
    damping_ratio: float = 1.0  # critical damping: no overshoot into the jamb
    kp_null: float = 10.0  # 1/s^2: weak pull to the staging posture in the arm's null space
    damping_ratio_null: float = 1.0
    payload_compensation: bool = True  # feed forward the held panel's weight (known load data)

    def validate(self) -> None:
        for key in ("kp_pos", "kp_rot", "kp_null"):
            if not getattr(self, key) > 0:
                raise ValueError(f"env.osc.{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("damping_ratio", "damping_ratio_null"):
            if not 0 <= getattr(self, key) <= 5:
                raise ValueError(f"env.osc.{key} must be in [0, 5], got {getattr(self, key)!r}")


class ArmDynamics(NamedTuple):
    """Arm quantities at one (qpos, qvel); arm dofs only."""

    tcp_pos: jax.Array  # (3,) suction-face position, world
    tcp_quat: jax.Array  # (4,) suction-face orientation, world
    tcp_vel: jax.Array  # (6,) linear, angular velocity of the suction face, world
    jac: jax.Array  # (6, 7) [linear; angular] Jacobian of the tcp
    jac_panel_com: jax.Array  # (3, 7) linear Jacobian of where the held panel's centre should be
    mass: jax.Array  # (7, 7) joint-space inertia, armature included
    bias: jax.Array  # (7,) Coriolis, centrifugal and gravity forces (MuJoCo's qfrc_bias)


def dense_mass(m: mjx.Model, qm: jax.Array) -> jax.Array:
    """Dense (nv, nv) mass matrix from MJX's qM: returned as is if dense, rebuilt if sparse.

    The sparse vector is MuJoCo's CSR layout (also Warp's `_impl.M`): row i holds M_rownnz[i]
    entries at M_rowadr[i], columns M_colind, ancestors first and the diagonal last; only the
    lower triangle is stored.
    """
    if qm.ndim == 2:
        return qm
    rows = np.repeat(np.arange(m.nv), m.M_rownnz)
    lower = jnp.zeros((m.nv, m.nv), qm.dtype).at[rows, m.M_colind].set(qm)
    return lower + jnp.tril(lower, -1).T


def arm_terms(m: mjx.Model, d: mjx.Data, info: SceneInfo) -> ArmDynamics:
    """Arm quantities from a JAX-impl data whose position and velocity stages are current
    (kinematics, com_pos, crb, com_vel, rne have run for its qpos/qvel)."""
    dof = info.arm_dof_adr
    tcp_pos = d.site_xpos[info.tcp_site]
    tcp_rot = d.site_xmat[info.tcp_site]
    panel_com = tcp_pos + tcp_rot[:, 2] * info.grasp_offset
    # Every arm dof is an ancestor of the gripper, so the body-tree mask of mjx.jac is all ones
    # on these columns: J_p = cdof_lin + cdof_ang x (p - subtree_com[root]), J_r = cdof_ang.
    cdof = d.cdof[dof]  # (7, 6) [angular, linear]
    root = d.subtree_com[m.body_rootid[info.gripper_body]]
    jac_lin = lambda p: (cdof[:, 3:] + jnp.cross(cdof[:, :3], p - root)).T  # (3, 7)
    jac = jnp.concatenate([jac_lin(tcp_pos), cdof[:, :3].T], axis=0)
    mass = dense_mass(m, d._impl.M)[jnp.ix_(dof, dof)]
    return ArmDynamics(
        tcp_pos=tcp_pos,
        tcp_quat=_mat_to_quat(tcp_rot),
        tcp_vel=jac @ d.qvel[dof],
        jac=jac,
        jac_panel_com=jac_lin(panel_com),
        mass=mass,
        bias=d.qfrc_bias[dof],
    )


def arm_dynamics(
    m: mjx.Model, template: mjx.Data, info: SceneInfo, qpos: jax.Array, qvel: jax.Array
) -> ArmDynamics:
    """`arm_terms` at (qpos, qvel), recomputed with MJX's JAX smooth functions.

    `m`/`template` are a JAX-impl model and a data of it; only qpos/qvel are taken from the
    simulation, so this works whichever implementation steps the physics.
    """
    d = template.replace(qpos=qpos, qvel=qvel)
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.crb(m, d)
    d = mjx.com_vel(m, d)
    d = mjx.rne(m, d)
    return arm_terms(m, d, info)


def _mat_to_quat(r: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3) to unit quaternion (4,), w >= 0 (branch-free Shepperd variant)."""
    t = jnp.trace(r)
    cands = jnp.stack(
        [
            jnp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.array(
                [r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - t, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]
            ),
            jnp.array(
                [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - t, r[1, 2] + r[2, 1]]
            ),
            jnp.array(
                [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - t]
            ),
        ]
    )
    # pick the numerically largest component's formula
    k = jnp.argmax(jnp.array([t, r[0, 0], r[1, 1], r[2, 2]]))
    q = cands[k]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def osc_torque(
    dyn: ArmDynamics,
    qpos_arm: jax.Array,
    qvel_arm: jax.Array,
    target_pos: jax.Array,
    target_quat: jax.Array,
    q_nominal: jax.Array,
    payload_on: jax.Array,
    cfg: OSCConfig,
    info: SceneInfo,
    gravity: float = 9.81,
) -> jax.Array:
    """Joint torques (7,) driving the suction face to (target_pos, target_quat)."""
    err = jnp.concatenate([target_pos - dyn.tcp_pos, orientation_error(target_quat, dyn.tcp_quat)])
    kp = jnp.array([cfg.kp_pos] * 3 + [cfg.kp_rot] * 3)
    kd = 2.0 * cfg.damping_ratio * jnp.sqrt(kp)
    acc_task = kp * err - kd * dyn.tcp_vel

    m_inv = jnp.linalg.inv(dyn.mass)
    lam_inv = dyn.jac @ m_inv @ dyn.jac.T
    # regularised inverse: Lambda stays bounded near singular postures
    lam = jnp.linalg.inv(lam_inv + 1e-6 * jnp.eye(6))
    tau_task = dyn.jac.T @ (lam @ acc_task)

    jbar = m_inv @ dyn.jac.T @ lam  # (7, 6) dynamically consistent pseudo-inverse
    null = jnp.eye(7) - dyn.jac.T @ jbar.T
    kd_null = 2.0 * cfg.damping_ratio_null * jnp.sqrt(cfg.kp_null)
    acc_null = cfg.kp_null * (q_nominal - qpos_arm) - kd_null * qvel_arm
    tau_null = null @ (dyn.mass @ acc_null)

    tau = tau_task + tau_null + dyn.bias
    if cfg.payload_compensation:
        # hold the panel's weight at its centre as if rigidly attached; off once suction is lost
        weight = jnp.array([0.0, 0.0, info.panel_mass * gravity])
        tau = tau + payload_on * (dyn.jac_panel_com.T @ weight)
    return jnp.clip(tau, -info.torque_limit, info.torque_limit)
