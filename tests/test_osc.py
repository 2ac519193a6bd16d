"""The jnp OSC and its dynamics terms against MuJoCo C on random configurations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from iil_jax.envs import osc, scene
from tests import reference


def _random_states(env, n, seed=0, around_staging=False):
    """Random arm states: anywhere in 80% of the joint ranges, or within 0.4 rad of the staging
    posture (the task's workspace, away from singular postures where float32 Lambda is poor)."""
    rng = np.random.default_rng(seed)
    info = env.info
    lo, hi = info.joint_range[:, 0], info.joint_range[:, 1]
    if around_staging:
        lo, hi = info.q_staging - 0.5, info.q_staging + 0.5
    for _ in range(n):
        d = mujoco.MjData(env.mj_model)
        d.qpos[info.arm_qpos_adr] = (
            rng.uniform(0.8 * lo, 0.8 * hi) if not around_staging else (rng.uniform(lo, hi))
        )
        d.qvel[info.arm_dof_adr] = rng.normal(0, 0.5, 7)
        pa = info.panel_qpos_adr
        d.qpos[pa : pa + 3] = [0.3, 0.0, 1.5]  # panel elsewhere: the arm terms must ignore it
        d.qvel[info.panel_dof_adr : info.panel_dof_adr + 6] = rng.normal(0, 0.2, 6)
        mujoco.mj_forward(env.mj_model, d)
        yield d


@pytest.fixture(scope="module")
def jit_dyn(env):
    """The controller's terms as the env computes them (on the arm-only model)."""
    return jax.jit(env.arm_dynamics)


def test_arm_only_model_gives_the_full_models_terms(env, jit_dyn):
    full = jax.jit(
        lambda qpos, qvel: osc.arm_dynamics(env.smooth_model, env._template, env.info, qpos, qvel)
    )
    for d in _random_states(env, 4, seed=2):
        q, v = jnp.asarray(d.qpos), jnp.asarray(d.qvel)
        for a, b in zip(jit_dyn(q, v), full(q, v), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_jacobian_mass_bias_match_mujoco_c(env, jit_dyn):
    for d in _random_states(env, 8):
        pos, quat, jac, mass, bias, jc = reference.arm_terms(env.mj_model, d, env.info)
        dyn = jit_dyn(jnp.asarray(d.qpos), jnp.asarray(d.qvel))
        np.testing.assert_allclose(dyn.tcp_pos, pos, atol=1e-5)
        assert abs(abs(float(np.dot(np.asarray(dyn.tcp_quat), quat))) - 1) < 1e-5
        np.testing.assert_allclose(dyn.jac, jac, atol=1e-5)
        np.testing.assert_allclose(dyn.jac_panel_com, jc, atol=1e-5)
        np.testing.assert_allclose(dyn.mass, mass, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(dyn.bias, bias, rtol=1e-4, atol=1e-3)


def test_sparse_mass_rebuild_matches_mj_fullM(env):
    """MuJoCo's CSR mass-matrix layout (C's d.M, MJX sparse, Warp's _impl.M) rebuilt densely."""
    mj = env.mj_model
    for d in _random_states(env, 3, seed=1):
        full = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, d, full)
        rebuilt = osc.dense_mass(env.smooth_model, jnp.asarray(d.M))
        np.testing.assert_allclose(rebuilt, full, rtol=1e-6, atol=1e-8)
    # MJX forced to sparse storage yields the same matrix through the same function
    sparse_mj = scene.build_spec(env.cfg.scene).compile()
    sparse_mj.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    m = mjx.put_model(sparse_mj, impl="jax")
    d = next(_random_states(env, 1, seed=2))
    dx = mjx.put_data(sparse_mj, _copy_state(sparse_mj, d))
    dx = jax.jit(lambda dx: mjx.crb(m, mjx.com_pos(m, mjx.kinematics(m, dx))))(dx)
    assert dx._impl.M.ndim == 1
    full = np.zeros((sparse_mj.nv, sparse_mj.nv))
    dc = _copy_state(sparse_mj, d)
    mujoco.mj_forward(sparse_mj, dc)
    mujoco.mj_fullM(sparse_mj, dc, full)
    np.testing.assert_allclose(osc.dense_mass(m, dx._impl.M), full, rtol=1e-4, atol=1e-6)


def _copy_state(m, d):
    out = mujoco.MjData(m)
    out.qpos[:] = d.qpos
    out.qvel[:] = d.qvel
    return out


def test_osc_torque_matches_numpy_reference(env, jit_dyn):
    cfg, info = env.cfg.osc, env.info
    rng = np.random.default_rng(3)
    torque = jax.jit(
        lambda dyn, qa, va, tp, tq, qn: osc.osc_torque(
            dyn, qa, va, tp, tq, qn, jnp.float32(1.0), cfg, info
        )
    )
    for d in _random_states(env, 8, seed=4, around_staging=True):
        pos, quat, *_ = reference.arm_terms(env.mj_model, d, info)
        target_pos = pos + rng.uniform(-0.02, 0.02, 3)
        dq = np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, rng.normal(size=3) / np.sqrt(3), np.deg2rad(4))
        target_quat = np.zeros(4)
        mujoco.mju_mulQuat(target_quat, dq, quat)
        q_nom = info.q_staging
        ref = reference.osc_torque(env.mj_model, d, info, target_pos, target_quat, q_nom, cfg)
        dyn = jit_dyn(jnp.asarray(d.qpos), jnp.asarray(d.qvel))
        qa, va = d.qpos[info.arm_qpos_adr], d.qvel[info.arm_dof_adr]
        out = torque(
            dyn,
            jnp.asarray(qa),
            jnp.asarray(va),
            jnp.asarray(target_pos),
            jnp.asarray(target_quat),
            jnp.asarray(q_nom),
        )
        np.testing.assert_allclose(out, ref, rtol=1e-3, atol=2e-2)
        assert np.all(np.abs(ref) < info.torque_limit)  # unsaturated: the law itself is compared


def test_rotation_helpers_roundtrip():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(16, 3))
    q = osc.quat_from_rotvec(jnp.asarray(v))
    np.testing.assert_allclose(osc.quat_to_rotvec(q), _wrap(v), atol=1e-5)
    for qi in np.asarray(q):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, qi.astype(np.float64))
        np.testing.assert_allclose(osc.quat_to_mat(jnp.asarray(qi)), mat.reshape(3, 3), atol=1e-5)
        back = osc._mat_to_quat(jnp.asarray(mat.reshape(3, 3), jnp.float32))
        assert abs(abs(float(np.dot(back, qi))) - 1) < 1e-5


def _wrap(v):
    """Rotation vectors mapped to the equivalent one of angle <= pi."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    wrapped = np.mod(angle + np.pi, 2 * np.pi) - np.pi
    return v / angle * wrapped
