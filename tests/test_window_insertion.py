"""The window-insertion env: agreement with MuJoCo C, task physics, jit hygiene."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from iil_jax.envs import (
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    STATE_DIM,
    EnvConfig,
    InitialCondition,
    SceneConfig,
    WindowInsertionEnv,
)
from iil_jax.envs import osc as osc_lib
from iil_jax.envs import scene as scene_lib
from iil_jax.envs.window_insertion import is_success, make_mj_data, wrench_features
from tests import reference

PUSH = jnp.array([1.0, 0, 0, 0, 0, 0, 1.0])  # full-speed push along the insertion axis, suction on


def _c_rollout(env, state, actions):
    """MuJoCo C + the numpy OSC reference, same control logic as env.step (suction held)."""
    m, info, cfg = env.mj_model, env.info, env.cfg
    d = make_mj_data(env, state)
    centre = info.staging_pos - info.insertion_axis * info.grasp_offset
    panel, tcp = [], []
    for a in np.asarray(actions, np.float64):
        mujoco.mj_forward(m, d)
        pos, quat, *_ = reference.arm_terms(m, d, info)
        target_pos = np.clip(
            pos + cfg.max_delta_pos * a[:3], centre - cfg.workspace, centre + cfg.workspace
        )
        dq = np.zeros(4)
        rv = np.deg2rad(cfg.max_delta_rot_deg) * a[3:6]
        angle = np.linalg.norm(rv)
        mujoco.mju_axisAngle2Quat(dq, rv / angle if angle > 0 else np.array([1.0, 0, 0]), angle)
        target_quat = np.zeros(4)
        mujoco.mju_mulQuat(target_quat, dq, quat)
        for _ in range(cfg.n_substeps):
            mujoco.mj_forward(m, d)
            d.ctrl[:7] = reference.osc_torque(
                m, d, info, target_pos, target_quat, info.q_staging, cfg.osc
            )
            mujoco.mj_step(m, d)
        pa = info.panel_qpos_adr
        panel.append(d.qpos[pa : pa + 3].copy())
        mujoco.mj_kinematics(m, d)
        tcp.append(d.site_xpos[info.tcp_site].copy())
    return np.array(panel), np.array(tcp)


def test_mjx_trajectory_matches_mujoco_c(env, jit_env):
    """Free-space moves, then a push that seats the panel against the stop (contact)."""
    reset, step = jit_env
    state = reset(jax.random.key(0), InitialCondition.make(pos_offset=(0.0, 0.0005, -0.0003)))
    actions = np.zeros((16, 7), np.float32)
    actions[:, 6] = 1.0
    actions[0:2, 1] = 0.4  # sideways
    actions[2:4, 1] = -0.4
    actions[4, 5] = 0.3  # yaw and back
    actions[5, 5] = -0.3
    actions[6:, 0] = 1.0  # push in and seat
    c_panel, c_tcp = _c_rollout(env, state, actions)
    x_panel, x_tcp, seated = [], [], []
    for a in actions:
        state = step(state, jnp.asarray(a))
        pa = env.info.panel_qpos_adr
        x_panel.append(np.asarray(state.data.qpos[pa : pa + 3]))
        x_tcp.append(np.asarray(state.obs["proprio"][14:17]))
        seated.append(float(state.info["success"]))
    x_panel, x_tcp = np.array(x_panel), np.array(x_tcp)
    # the sequence does seat (the success test passes at some step; the still-pressing arm may
    # rock the seated panel past the 1 cm/s speed bound again, which is not what is checked here)
    assert max(seated) == 1.0
    err = np.abs(x_panel - c_panel)
    print("panel |MJX - C| per step (mm), x y z:\n", np.round(err * 1e3, 4))
    # Stated tolerance. Free space (first 10 steps): 0.02 mm for the tcp and the panel. In contact:
    # 0.1 mm along the insertion axis; laterally the panel floats inside the gap, where MJX (4
    # contacts per box pair) and C (up to 8) may rest it against different jambs, so up to half
    # the clearance.
    np.testing.assert_allclose(x_tcp[:10], c_tcp[:10], atol=2e-5)
    np.testing.assert_allclose(x_panel[:10], c_panel[:10], atol=2e-5)
    assert err[:, 0].max() < 1e-4
    assert err[:, 1:].max() < env.info.clearance / 2


def test_split_substep_equals_mjx_step(env, jit_env):
    """The JAX-impl substep (controller between MJX's forward stages) is exactly mjx.step."""
    from mujoco import mjx

    reset, _ = jit_env
    state = reset(jax.random.key(0), InitialCondition.make((0, 0, 0), (0, 0, 1.0)))
    tau = jnp.asarray(np.random.default_rng(0).uniform(-20, 20, 7), jnp.float32)
    control = lambda dyn, d: jnp.zeros_like(d.ctrl).at[:7].set(tau + 0 * dyn.bias)
    m = env._world_model(state.info["friction"])
    ours = jax.jit(lambda d: env._physics_substep(m, d, control))(state.data)
    ref = jax.jit(lambda d: mjx.step(m, d.replace(ctrl=d.ctrl.at[:7].set(tau))))(state.data)
    np.testing.assert_allclose(ours.qpos, ref.qpos, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ours.qvel, ref.qvel, rtol=0, atol=1e-6)


def _push(step, state, n, action=PUSH):
    """Steps `n` times; returns the final state and the per-step metrics as numpy arrays."""
    hist = []
    for _ in range(n):
        state = step(state, action)
        hist.append({k: float(v) for k, v in state.metrics.items()})
    return state, {k: np.array([h[k] for h in hist]) for k in hist[0]}


def test_aligned_push_seats_and_succeeds(env, jit_env):
    reset, step = jit_env
    state = reset(jax.random.key(0), InitialCondition.make())
    state, hist = _push(step, state, 10)
    assert hist["env/success"].max() == 1.0
    first = int(np.argmax(hist["env/success"]))
    assert first < 10 and float(state.info["terminated"]) == 1.0
    assert hist["env/insertion_depth"][first] == pytest.approx(
        env.cfg.scene.panel_thickness, abs=2e-3
    )
    assert hist["env/max_penetration"].max() < env.info.clearance / 4


@pytest.mark.parametrize(
    "pos_offset, rot_offset",
    [
        ((0, 0, 0), (1.0, 0, 0)),  # 1 deg about the insertion axis: entry wedging
        ((0, 0, 0), (0, 0, 5.0)),  # 5 deg yaw
        ((0, 0.003, 0), (0, 0, 5.0)),  # 5 deg yaw with 3 mm lateral offset
        ((0, 0, -0.002), (0, 3.0, 0)),  # 3 deg pitch, 2 mm low
    ],
    ids=["roll1", "yaw5", "yaw5_y3mm", "pitch3_z2mm"],
)
def test_inadmissible_rotations_jam(env, jit_env, pos_offset, rot_offset):
    """A straight push cannot seat what the clearance cannot admit: no seating, contact force
    builds up and stays, and the panel never sinks into the buck."""
    reset, step = jit_env
    state = reset(jax.random.key(0), InitialCondition.make(pos_offset, rot_offset))
    state, hist = _push(step, state, 25)
    assert hist["env/success"].max() == 0.0
    assert hist["env/insertion_depth"][-1] < env.cfg.scene.panel_thickness - 0.01
    force = hist["env/max_contact_force"]
    # free at first, then a sustained (stick-slip, so fluctuating) jamming force
    assert force[0] == 0.0 and force[-5:].mean() > 50.0 and force.max() > 100.0
    assert hist["env/max_penetration"].max() < env.info.clearance / 4


def test_friction_is_per_world_and_matters(env, jit_env):
    """Buck friction comes from the world's own model field: same pose, different mu, different
    outcome of a jam-prone push (the 3 deg pitch, 2 mm low case)."""
    reset, step = jit_env
    depths = []
    for mu in (0.4, 0.8):
        state = reset(jax.random.key(0), InitialCondition.make((0, 0, 0.0), (0, 0, 2.5), mu))
        state, hist = _push(step, state, 12, jnp.array([1.0, 0, 0, 0, 0, 0.05, 1.0]))
        depths.append(hist["env/insertion_depth"])
    assert np.abs(depths[0] - depths[1]).max() > 1e-4


def test_same_key_same_trajectory(jit_env):
    reset, step = jit_env
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(-1, 1, (6, 7)).astype(np.float32)).at[:, 6].set(1.0)
    runs = []
    for _ in range(2):
        state = reset(jax.random.key(7), InitialCondition.make((0.001, 0, 0), (0, 1.0, 0), 0.5))
        traj = []
        for a in actions:
            state = step(state, a)
            traj.append(np.asarray(state.data.qpos))
        runs.append(np.array(traj))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_observation_shapes_and_values(env, jit_env):
    reset, _ = jit_env
    state = reset(jax.random.key(0), InitialCondition.make())
    assert env.cfg.obs_mode == "state"  # the default
    assert set(state.obs) == {"proprio", "state"}
    assert state.obs["proprio"].shape == (18,) and state.obs["state"].shape == (STATE_DIM,)
    assert STATE_DIM == PROPRIO_DIM + 6 + 6 and PRIVILEGED_DIM == PROPRIO_DIM + 12 + 6 + 5
    assert state.info["privileged"].shape == (PRIVILEGED_DIM,)
    assert state.info["privileged"].dtype == jnp.float32
    chex.assert_tree_all_finite((state.obs, state.info["privileged"]))
    # proprio = (q, qdot, suction-face position, g)
    np.testing.assert_allclose(state.obs["proprio"][:7], env.info.q_staging, atol=1e-4)
    assert float(state.obs["proprio"][17]) == 1.0
    np.testing.assert_array_equal(state.obs["state"][:PROPRIO_DIM], state.obs["proprio"])
    np.testing.assert_array_equal(state.info["privileged"][:PROPRIO_DIM], state.obs["proprio"])
    spec = env.observation_spec()
    assert spec == {"proprio": ((PROPRIO_DIM,), jnp.float32), "state": ((STATE_DIM,), jnp.float32)}


def _observe_as(env, state, key, **overrides):
    """The observation and privileged vector of `state`'s data under another EnvConfig (another
    obs mode or noise), without compiling another reset or step."""
    other = WindowInsertionEnv(dataclasses.replace(env.cfg, **overrides))

    def observe(data, attached, key):
        dyn = other.arm_dynamics(data.qpos, data.qvel)
        return other._observe(other._summarise(data, dyn, attached), data, dyn, key)

    return jax.jit(observe)(state.data, state.info["attached"], key), other


def test_observation_modes(env, jit_env):
    """privileged: today's 41-D vector, exactly what the installer decodes; proprio: 18-D only;
    state without noise: the true pose error in the privileged vector's scaling."""
    reset, _ = jit_env
    init = InitialCondition.make((0.002, -0.001, 0.003), (1.0, -2.0, 3.0))
    state = reset(jax.random.key(0), init)
    (obs, privileged), other = _observe_as(env, state, jax.random.key(1), obs_mode="privileged")
    assert set(obs) == {"proprio", "privileged"}
    assert other.observation_spec()["privileged"] == ((PRIVILEGED_DIM,), jnp.float32)
    np.testing.assert_array_equal(obs["privileged"], privileged)
    np.testing.assert_allclose(privileged, state.info["privileged"], rtol=1e-6, atol=1e-6)
    (obs, _), other = _observe_as(env, state, jax.random.key(1), obs_mode="proprio")
    assert set(obs) == set(other.observation_spec()) == {"proprio"}
    (obs, _), _ = _observe_as(
        env, state, jax.random.key(1), pose_noise_pos=0.0, pose_noise_rot_deg=0.0
    )
    p = PROPRIO_DIM
    np.testing.assert_allclose(obs["state"][p : p + 6], privileged[p : p + 6], atol=1e-6)
    np.testing.assert_allclose(obs["state"][p : p + 3], [-11.0 + 0.2, -0.1, 0.3], atol=1e-4)
    np.testing.assert_allclose(obs["state"][p + 3 : p + 6], [0.2, -0.4, 0.6], atol=1e-5)


def test_state_obs_pose_is_a_noisy_estimate(env, jit_env):
    """The state obs holds the pose error to the seat only as a vision system would estimate it:
    it differs from the true error by seeded i.i.d. Gaussian noise of the configured size, new
    each step; it carries no per-surface force (its last 6 entries are the flange wrench)."""
    reset, step = jit_env
    init = InitialCondition.make((0.001, 0.002, -0.001), (0.5, -1.0, 2.0))
    p, cfg = PROPRIO_DIM, env.cfg
    scale = np.array([cfg.pose_noise_pos * 100.0] * 3 + [cfg.pose_noise_rot_deg / 5.0] * 3)
    same = [reset(jax.random.key(3), init) for _ in range(2)]
    np.testing.assert_array_equal(same[0].obs["state"], same[1].obs["state"])
    errors = []
    for seed in range(48):
        state = reset(jax.random.key(seed), init)
        # the same start from every key: only the estimate's noise differs
        np.testing.assert_allclose(state.obs["proprio"], same[0].obs["proprio"], atol=1e-6)
        truth = np.asarray(state.info["privileged"][p : p + 6])
        errors.append(np.asarray(state.obs["state"][p : p + 6]) - truth)
    errors = np.array(errors) / scale  # (48, 6) in units of the configured std
    assert np.all(np.abs(errors).max(axis=0) > 0.5)  # every axis shows its noise
    np.testing.assert_allclose(errors.std(axis=0).mean(), 1.0, atol=0.15)
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=4.0 / np.sqrt(48))
    assert len({tuple(e) for e in np.round(errors, 6)}) == 48  # no two keys alike
    # and it is drawn afresh every step, the same way from the same state
    hold = jnp.array([0, 0, 0, 0, 0, 0, 1.0])
    a, b = step(same[0], hold), step(same[0], hold)
    np.testing.assert_array_equal(a.obs["state"], b.obs["state"])
    c = step(a, hold)
    noise = [s.obs["state"][p : p + 6] - s.info["privileged"][p : p + 6] for s in (a, c)]
    assert np.abs(np.asarray(noise[0] - noise[1]) / scale).max() > 0.5
    # what follows the pose estimate is the flange wrench, nothing per surface
    wrench = env.flange_wrench(a.data, env.arm_dynamics(a.data.qpos, a.data.qvel))
    # the reference is computed outside the jitted step (other fusion, float32 rounding
    # through the arm's dynamics): seen 1.03e-5 apart on one CPU, on features of order 1
    np.testing.assert_allclose(a.obs["state"][p + 6 :], wrench_features(wrench), atol=1e-4)


def _c_flange_wrench(env, state):
    """The flange wrench from MuJoCo C at `state` with the env's last torques:
    (J J^T)^-1 J qfrc_constraint, J from mj_jacSite at the suction face."""
    m, info = env.mj_model, env.info
    d = make_mj_data(env, state)
    d.ctrl[:] = np.asarray(state.data.ctrl)
    mujoco.mj_forward(m, d)
    jac_pos, jac_rot = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jac_pos, jac_rot, info.tcp_site)
    jac = np.concatenate([jac_pos, jac_rot])[:, info.arm_dof_adr]
    return np.linalg.solve(jac @ jac.T, jac @ d.qfrc_constraint[info.arm_dof_adr])


def test_flange_wrench_matches_mujoco_c_and_the_panel_weight(env, jit_env):
    reset, step = jit_env
    wrench = jax.jit(lambda d: env.flange_wrench(d, env.arm_dynamics(d.qpos, d.qvel)))
    state = reset(jax.random.key(0), InitialCondition.make((0.001, 0.002, -0.001), (1, 2, -3)))
    # at reset: the same forward pass (pose, held by the controller) in MJX and in C
    np.testing.assert_allclose(wrench(state.data), _c_flange_wrench(env, state), atol=0.01)
    # held still in free space: the panel's weight, m g down, at its centre 30 mm ahead of the
    # suction face
    hold = jnp.array([0, 0, 0, 0, 0, 0, 1.0])
    for _ in range(4):
        state = step(state, hold)
    weight = env.info.panel_mass * -env.mj_model.opt.gravity[2]
    pa = env.info.panel_qpos_adr
    lever = np.asarray(state.data.qpos[pa : pa + 3] - state.obs["proprio"][14:17])
    assert np.linalg.norm(lever) == pytest.approx(env.info.grasp_offset, abs=1e-4)
    expect = np.concatenate([[0, 0, -weight], np.cross(lever, [0, 0, -weight])])
    np.testing.assert_allclose(wrench(state.data), expect, atol=0.05)
    # against C at the same state: the constraint forces come from two iterative solvers (MJX
    # in float32, C in float64); the weight's 58.8 N were seen 0.054 N (0.09%) apart on one
    # CPU and within 0.05 N on others
    c_wrench = _c_flange_wrench(env, state)
    np.testing.assert_allclose(wrench(state.data), c_wrench, rtol=2e-3, atol=0.05)
    # jammed (5 deg yaw, pushed): ~230 N against the buck, within 2% of C's at the same state
    state = reset(jax.random.key(0), InitialCondition.make((0, 0, 0), (0, 0, 5.0)))
    for _ in range(10):
        state = step(state, PUSH)
    ours, ref = np.asarray(wrench(state.data)), _c_flange_wrench(env, state)
    assert ours[0] < -150.0
    np.testing.assert_allclose(ours, ref, atol=0.02 * np.linalg.norm(ref[:3]))


@pytest.mark.parametrize("angle_deg, seated", [(17.0, True), (19.0, False)])
def test_success_needs_the_rotation_angle_within_arccos_success_cos(angle_deg, seated):
    """success_cos bounds the cosine of the rotation angle (0.95: 18.2 deg), not the quaternion
    dot product (cos of half the angle, which admitted 36 deg)."""
    cfg = EnvConfig()
    seat = osc_lib.quat_from_rotvec(jnp.array([0.1, -0.2, 0.3]))
    axis = jnp.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    turn = osc_lib.quat_from_rotvec(jnp.deg2rad(angle_deg) * axis)
    quat = osc_lib.quat_mul(turn, seat)
    ok = dict(pos_err=jnp.array([0.001, 0.0, -0.001]), lin_vel=jnp.array([0.0, 0.005, 0.0]))
    assert bool(is_success(cfg, quat=quat, seat_quat=seat, **ok)) is seated
    assert bool(is_success(cfg, quat=-quat, seat_quat=seat, **ok)) is seated  # q ~ -q
    assert bool(is_success(cfg, quat=seat, seat_quat=seat, **ok))
    # the other conditions: 2.5 mm off, or 1.1 cm/s
    off = {**ok, "pos_err": jnp.array([0.0025, 0.0, 0.0])}
    assert not bool(is_success(cfg, quat=seat, seat_quat=seat, **off))
    moving = {**ok, "lin_vel": jnp.array([0.011, 0.0, 0.0])}
    assert not bool(is_success(cfg, quat=seat, seat_quat=seat, **moving))


def test_release_drops_the_panel(env, jit_env):
    """g < 0 releases suction in free space: the panel falls, the episode terminates unseated."""
    reset, step = jit_env
    state = reset(jax.random.key(0), InitialCondition.make())
    release = jnp.array([0, 0, 0, 0, 0, 0, -1.0])
    for _ in range(6):
        state = step(state, release)
        if float(state.done):
            break
    assert float(state.info["terminated"]) == 1.0 and float(state.reward) == 0.0
    assert float(state.obs["proprio"][17]) == 0.0
    assert float(state.metrics["env/suction_slip"]) > env.cfg.slip_limit


def test_diverged_world_is_flagged_and_never_nan(env, jit_env):
    reset, step = jit_env
    state = reset(jax.random.key(0), InitialCondition.make())
    bad = state.replace(data=state.data.replace(qvel=state.data.qvel.at[0].set(jnp.nan)))
    out = step(bad, PUSH)
    assert float(out.info["diverged"]) == 1.0 and float(out.metrics["env/diverged"]) == 1.0
    assert float(out.done) == 1.0 and float(out.info["truncated"]) == 1.0
    assert float(out.info["terminated"]) == 0.0 and float(out.reward) == 0.0
    chex.assert_tree_all_finite(out.obs)
    fast = state.replace(data=state.data.replace(qvel=state.data.qvel.at[1].set(1e4)))
    assert float(step(fast, PUSH).info["diverged"]) == 1.0


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"impl": "cuda"}, "env.impl"),
        ({"obs_mode": "rgb"}, "env.obs_mode='rgb'; allowed: state, privileged, proprio, pixels"),
        ({"pose_noise_pos": -1e-4}, "env.pose_noise_pos"),
        ({"pose_noise_rot_deg": -0.1}, "env.pose_noise_rot_deg"),
        ({"horizon": 0}, "env.horizon"),
        ({"scene": SceneConfig(clearance=-0.001)}, "env.scene.clearance"),
        ({"friction_low": 0.9}, "env.friction_low"),
    ],
)
def test_bad_config_is_rejected_naming_the_key(overrides, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        WindowInsertionEnv(EnvConfig(**overrides))


def test_clearance_from_compiled_geometry():
    """Opening = panel + clearance in width and height, measured between jamb faces."""
    for clearance in (0.002, 0.003):
        m, info = scene_lib.build(SceneConfig(clearance=clearance))
        (pl, sl), (pr, sr), (ph, sh), (ps, ss) = (
            (m.geom_pos[m.geom(n).id], m.geom_size[m.geom(n).id])
            for n in ("buck_left", "buck_right", "buck_head", "buck_sill")
        )
        width = (pr[1] - sr[1]) - (pl[1] + sl[1])
        height = (ph[2] - sh[2]) - (ps[2] + ss[2])
        panel = 2 * m.geom_size[m.geom("window").id]
        assert width == pytest.approx(panel[0] + clearance, abs=1e-9)
        assert height == pytest.approx(panel[1] + clearance, abs=1e-9)
        assert info.clearance == clearance
        # the stop sits right behind the jambs; only the panel and buck_* can collide
        assert ps[0] == pytest.approx(m.geom_pos[m.geom("buck_stop").id][0] - sl[0] - 0.01)
        arm = [
            i
            for i in range(m.ngeom)
            if m.geom_bodyid[i] not in (0, info.panel_body)
            and m.body_rootid[m.geom_bodyid[i]] != m.body("buck").id
        ]
        assert all(m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0 for i in arm)


@pytest.mark.slow  # Warp's kernels compile for the CPU
def test_warp_reports_each_step_whose_solver_stops_at_its_limit_and_prints_nothing(capfd):
    """Warp's kernels printed two lines for every world and substep whose Newton solve stopped
    at its iteration limit (6.8-10 MB of log per GPU training run). The step reports it as
    env/solver_iteration_limit instead, for that step alone (Warp's flag is sticky)."""
    pytest.importorskip("warp")
    from mujoco.mjx.third_party import mujoco_warp as mjw

    from iil_jax.envs import BatchEnv

    scene = SceneConfig(solver_iterations=1)  # one Newton iteration: the limit, once in motion
    batch = BatchEnv(WindowInsertionEnv(EnvConfig(impl="warp", num_envs=2, scene=scene)), 2)
    state = jax.jit(batch.reset)(jax.random.key(0))
    stale = state.data._impl.overflow | int(mjw.OverflowType.ITERATIONS)  # as if set before
    state = state.replace(data=state.data.replace(_impl=state.data._impl.replace(overflow=stale)))
    step = jax.jit(batch.step)
    hits = []
    for _ in range(4):
        state = step(state, jnp.tile(PUSH, (2, 1)))
        hits.append(np.asarray(state.metrics["env/solver_iteration_limit"]).tolist())
    # at rest one iteration converges, so the stale flag was cleared; moving, it does not
    assert hits[0] == [0.0, 0.0] and hits[-1] == [1.0, 1.0]
    assert "solver iterations limit" not in capfd.readouterr().out


_FIRST_STEP = """
import os, sys
from pathlib import Path
import jax, jax.numpy as jnp
from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv, warp_kernels
cfg = EnvConfig(impl="warp", num_envs=2)
if sys.argv[1] == "ahead":
    assert warp_kernels.build(cfg) == ""
cache = Path(os.environ["WARP_CACHE_PATH"])
modules = lambda: {p.name for p in cache.glob("*/wp_*")}  # <warp version>/wp_<module>_<hash>
before = modules()
batch = BatchEnv(WindowInsertionEnv(cfg), 2)
state = jax.block_until_ready(jax.jit(batch.step)(jax.jit(batch.reset)(jax.random.key(0)),
                                                  jnp.zeros((2, 7))))
assert bool(jnp.isfinite(state.data.qpos).all())
print(len(before), len(modules() - before))
"""


def test_a_failed_or_hung_warp_kernel_build_is_reported_not_raised(monkeypatch):
    """`warp_kernels.build` says what went wrong (a run then logs it and lets each module
    build at its first launch) instead of raising or waiting forever."""
    from iil_jax.envs import warp_kernels

    cfg = EnvConfig(impl="warp", num_envs=2)
    assert warp_kernels.build(cfg, timeout_s=0.01) == "no exit after 0 s"
    monkeypatch.setenv("JAX_PLATFORMS", "no_such_platform")  # the child fails at its first step
    assert warp_kernels.build(cfg).startswith("exit status ")
    for bad in (["not json"], ["[]"], ['{"impl": "warp", "no_such_key": 1}'], []):
        with pytest.raises(SystemExit, match=r"usage: python -m iil_jax\.envs\.warp_kernels"):
            warp_kernels.main(bad)


@pytest.mark.slow  # Warp's kernels compile for the CPU twice, in fresh caches (about 2 min)
def test_warp_kernels_built_by_the_child_process_are_all_a_reset_and_a_step_launch(tmp_path):
    """`envs.warp_kernels` (a run starts it beside XLA's compilation) leaves in Warp's kernel
    cache every module the env's batched reset and step use: the process that then steps
    builds none, where without it the first step builds them all."""
    pytest.importorskip("warp")

    def first_step(mode):
        cache = tmp_path / mode
        cache.mkdir()
        env = {**os.environ, "WARP_CACHE_PATH": str(cache)}
        done = subprocess.run([sys.executable, "-c", _FIRST_STEP, mode], env=env,
                              capture_output=True, text=True, timeout=900)  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        return [int(n) for n in done.stdout.split()[-2:]]

    built_ahead, built_at_step = first_step("ahead")
    assert built_ahead > 20 and built_at_step == 0
    assert first_step("at_first_step") == [0, built_ahead]  # the same modules, built by the step
