"""Plain MuJoCo C + numpy references for the jitted env (float64, no JAX)."""

from __future__ import annotations

import mujoco
import numpy as np

from iil_jax.envs.osc import OSCConfig
from iil_jax.envs.scene import SceneInfo


def arm_terms(m: mujoco.MjModel, d: mujoco.MjData, info: SceneInfo):
    """tcp pose, 6x7 Jacobian, 7x7 mass matrix, bias and payload Jacobian from MuJoCo C.

    Expects mj_forward (or at least kinematics, comPos, crb, rne) to have run on `d`.
    """
    dof = info.arm_dof_adr
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, info.tcp_site)
    jac = np.vstack([jp, jr])[:, dof]
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    rot = d.site_xmat[info.tcp_site].reshape(3, 3)
    pos = d.site_xpos[info.tcp_site].copy()
    com = pos + rot[:, 2] * info.grasp_offset
    jc = np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jc, None, com, info.gripper_body)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[info.tcp_site])
    return pos, quat, jac, full[np.ix_(dof, dof)], d.qfrc_bias[dof].copy(), jc[:, dof]


def orientation_error(target_quat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    conj = quat * np.array([1, -1, -1, -1])
    rel = np.zeros(4)
    mujoco.mju_mulQuat(rel, target_quat, conj)
    err = np.zeros(3)
    mujoco.mju_quat2Vel(err, rel, 1.0)
    if rel[0] < 0:  # shortest rotation
        mujoco.mju_quat2Vel(err, -rel, 1.0)
    return err


def osc_torque(
    m, d, info: SceneInfo, target_pos, target_quat, q_nominal, cfg: OSCConfig, payload_on=1.0
):
    """Numpy transcription of the OSC law in iil_jax.envs.osc (from the formula, not the code)."""
    pos, quat, jac, mass, bias, jc = arm_terms(m, d, info)
    qa, va = d.qpos[info.arm_qpos_adr], d.qvel[info.arm_dof_adr]
    err = np.concatenate([target_pos - pos, orientation_error(target_quat, quat)])
    kp = np.array([cfg.kp_pos] * 3 + [cfg.kp_rot] * 3)
    kd = 2 * cfg.damping_ratio * np.sqrt(kp)
    vel = jac @ va
    minv = np.linalg.inv(mass)
    lam = np.linalg.inv(jac @ minv @ jac.T + 1e-6 * np.eye(6))
    tau = jac.T @ lam @ (kp * err - kd * vel)
    jbar = minv @ jac.T @ lam
    null = np.eye(7) - jac.T @ jbar.T
    kdn = 2 * cfg.damping_ratio_null * np.sqrt(cfg.kp_null)
    tau += null @ mass @ (cfg.kp_null * (q_nominal - qa) - kdn * va)
    tau += bias
    if cfg.payload_compensation:
        tau += payload_on * jc.T @ np.array([0, 0, info.panel_mass * -m.opt.gravity[2]])
    return np.clip(tau, -info.torque_limit, info.torque_limit)
