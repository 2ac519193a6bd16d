"""The window-insertion task as a pure-functional, vmappable environment (MuJoCo Playground style).

One world:  `reset(key, init=None) -> State`,  `step(state, action) -> State`.
Batches of worlds and auto-reset live in `wrappers.py`.

Control: the policy acts at 10 Hz with a = [dp (3), dr (3), g] in [-1, 1]^7. dp and dr move the
target pose of the suction face by at most `max_delta_pos` m and `max_delta_rot_deg` deg per axis
from its *current* pose (so a push can never command more than one step of penetration), g > 0
engages suction. Between decisions the OSC of `osc.py` runs at 500 Hz for 50 MJX substeps.

Episode end: `terminated` at success (reward 1) or when the panel is dropped (reward 0);
`truncated` at the horizon (600 steps) or when the world diverged; the two never mix, so a
learner can bootstrap through timeouts and not through terminal states.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from iil_jax.envs import mjx_data, osc, render, scene
from iil_jax.envs.config import (
    ACTION_DIM,
    CAMERAS,
    IMAGE_SHAPE,
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    STATE_DIM,
    WRENCH_FORCE_SCALE,
    WRENCH_TORQUE_SCALE,
    EnvConfig,
    InitialCondition,
)
from iil_jax.envs.osc import quat_conj, quat_from_rotvec, quat_mul, quat_to_rotvec


@struct.dataclass
class State:
    """One world. `done` = terminated or truncated; `info` carries what `step` needs next."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class WindowInsertionEnv:
    """Pure-functional window insertion. Construct once (host work); `reset`/`step` are jittable."""

    def __init__(self, cfg: EnvConfig | None = None):
        cfg = cfg or EnvConfig()
        cfg.validate()
        self.cfg = cfg
        self.mj_model, self.info = scene.build(cfg.scene)
        # The OSC and observations always use the JAX implementation's smooth functions (exact,
        # fresh kinematics for either backend); `step_model` is what advances the physics.
        # this process's own device (MJX's default, jax.devices()[0], belongs to process 0 of a
        # multi-host run); the batch is placed over the mesh later
        device = jax.local_devices()[0]
        self.smooth_model = mjx.put_model(self.mj_model, device=device, impl="jax")
        self._template = mjx.make_data(self.smooth_model, device=device)
        # the controller's kinematics and dynamics, wherever they are recomputed from (qpos,
        # qvel), run on the arm alone (identical terms, about half the work; see build_arm)
        arm = scene.build_arm(cfg.scene)
        assert arm.nq == arm.nv == ACTION_DIM and list(self.info.arm_qpos_adr) == list(range(7))
        self.arm_model = mjx.put_model(arm, device=device, impl="jax")
        self._arm_template = mjx.make_data(self.arm_model, device=device)
        if cfg.impl == "jax":
            self.step_model = self.smooth_model
            self._step_template = self._template
        else:
            # MuJoCo Warp's line search stops at ls_iterations and warns; 50 lets it converge in
            # contact (measured), and costs nothing where it converges sooner
            warp_model = scene.build_spec(cfg.scene).compile()
            warp_model.opt.ls_iterations = max(cfg.scene.ls_iterations, 50)
            step_model = mjx.put_model(warp_model, device=device, impl=cfg.impl)
            # Warp prints a line from the kernel for every world and substep whose Newton solve
            # stops at `iterations` (tens of thousands per run in contact); it is counted as
            # env/solver_iteration_limit instead. Every other overflow warning stays on.
            from mujoco.mjx.third_party import mujoco_warp as mjw

            self._iteration_bit = int(mjw.OverflowType.ITERATIONS)
            opt = step_model.opt._impl
            opt = opt.replace(warn_overflow=opt.warn_overflow & ~self._iteration_bit)
            self.step_model = step_model.replace(opt=step_model.opt.replace(_impl=opt))
            # Warp preallocates contacts for all worlds together and constraint rows per world
            per_world = cfg.warp_contacts_per_world
            self._step_template = mjx.make_data(
                warp_model,
                device=device,
                impl=cfg.impl,
                naconmax=cfg.num_envs * per_world,
                njmax=4 * per_world + 6 * self.mj_model.neq,  # pyramid rows + the suction weld
            )
        # the JAX-impl substep mirrors mjx.step for the semi-implicit Euler integrator
        assert self.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
        self._base_friction = jnp.asarray(self.mj_model.geom_friction)
        # pixels mode: a JAX ray caster (render.py), which runs on CPU and inside vmap alike
        self.renderer = self.build_renderer() if cfg.obs_mode == "pixels" else None
        self._gravity = float(-self.mj_model.opt.gravity[2])
        # One world's reset, step and controller terms, each jitted once for the env: a run's
        # programs (demonstrations, collection, evaluation, init) all call them, and a nested
        # jit is traced once per shape for all of its callers rather than once per caller
        # (tracing MJX is slow Python work). XLA inlines nested jits: the compiled programs
        # are the same.
        self._jit_reset = jax.jit(self._reset, static_argnames="images")
        self._jit_step = jax.jit(self._step, static_argnames="images")
        self._jit_arm_dynamics = jax.jit(self._arm_dynamics)

    def build_warp_kernels(self) -> None:
        """impl=warp: one world's `mjx.forward` and `mjx.step` on this env's stepping model, run
        once so that Warp compiles every kernel module a reset and a step launch now, into its
        kernel cache (`envs.warp_kernels` runs it in a process of its own while a run compiles
        its programs). No-op for impl=jax."""
        if self.cfg.impl == "jax":
            return

        def physics(friction):  # (1, n_buck): a batch of one world, vmapped as the env's are
            def world(f):
                m = self._world_model(f)
                return mjx.step(m, mjx.forward(m, self._step_template))

            return jax.vmap(world)(friction)

        friction = self._base_friction[jnp.asarray(self.info.buck_geoms), 0]
        jax.block_until_ready(jax.jit(physics)(friction[None]))

    def build_renderer(self) -> render.Renderer:
        """The ray caster, each camera culled to the geoms it can see around the insertion: at
        the staging pose, within the staging-to-seat travel plus a margin for the start noise
        (5 mm, 5 deg over the panel) and recoveries. Anything else is still drawn exactly, on
        the steps where it may be in view (render.py, Culling)."""
        info = self.info
        qpos = np.array(self._template.qpos)
        qpos[info.arm_qpos_adr] = info.q_staging
        pa = info.panel_qpos_adr
        qpos[pa : pa + 3], qpos[pa + 3 : pa + 7] = info.staging_pos, info.seat_quat
        margin = float(np.linalg.norm(info.seat_pos - info.staging_pos)) + 0.04
        h, w = IMAGE_SHAPE[:2]
        cull = qpos if self.cfg.render_cull else None
        return render.Renderer.build(
            self.mj_model, CAMERAS, h, w, cull_qpos=cull, cull_margin=margin
        )

    def render_world(self, qpos: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        """Camera images of one world at `qpos` (nq,): ({camera: uint8 (H, W, 3)}, bool ()
        whether the full geom sets were needed). Fresh kinematics of this qpos: the stepped data's
        geom poses predate the last substep's integration, and recomputing them with the JAX
        smooth model gives the same images whichever impl stepped the physics."""
        return render.render_rgb(
            self.renderer, render.pose_data(self.smooth_model, self._template, qpos)
        )

    def render_batch(self, qpos: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        """`render_world` for a batch (N, nq) with one culling decision for all: ({camera: uint8
        (N, H, W, 3)}, bool ())."""
        poses = jax.vmap(lambda q: render.pose_data(self.smooth_model, self._template, q))(qpos)
        return render.render_batch(self.renderer, poses)

    # ------------------------------------------------------------------ properties
    @property
    def action_size(self) -> int:
        return ACTION_DIM

    def arm_dynamics(self, qpos: jax.Array, qvel: jax.Array) -> osc.ArmDynamics:
        """Tcp pose, Jacobians, arm mass matrix and bias at the full model's (qpos, qvel)."""
        return self._jit_arm_dynamics(qpos, qvel)

    def _arm_dynamics(self, qpos: jax.Array, qvel: jax.Array) -> osc.ArmDynamics:
        arm = self.info.arm_qpos_adr
        return osc.arm_dynamics(
            self.arm_model, self._arm_template, self.info, qpos[arm], qvel[self.info.arm_dof_adr]
        )

    def observation_spec(self) -> dict[str, tuple[tuple[int, ...], Any]]:
        """Shapes and dtypes of `State.obs` for this obs_mode."""
        spec = {"proprio": ((PROPRIO_DIM,), jnp.float32)}
        vector = {"state": STATE_DIM, "privileged": PRIVILEGED_DIM}
        if self.cfg.obs_mode in vector:
            spec[self.cfg.obs_mode] = ((vector[self.cfg.obs_mode],), jnp.float32)
        if self.cfg.obs_mode == "pixels":
            spec.update({name: (IMAGE_SHAPE, jnp.uint8) for name in CAMERAS})
        return spec

    # ------------------------------------------------------------------ reset
    def sample_initial_condition(self, key: jax.Array) -> InitialCondition:
        """Draws the paper's randomisation: +-5 mm, +-5 deg, mu ~ U[0.4, 0.8] per surface."""
        c = self.cfg
        k_pos, k_rot, k_mu = jax.random.split(key, 3)
        n = len(scene.BUCK_SURFACES)
        return InitialCondition(
            pos_offset=jax.random.uniform(k_pos, (3,), minval=-c.pos_noise, maxval=c.pos_noise),
            rot_offset_deg=jax.random.uniform(
                k_rot, (3,), minval=-c.rot_noise_deg, maxval=c.rot_noise_deg
            ),
            friction=jax.random.uniform(k_mu, (n,), minval=c.friction_low, maxval=c.friction_high),
        )

    def _panel_start(self, init: InitialCondition) -> tuple[jax.Array, jax.Array]:
        rot = quat_from_rotvec(jnp.deg2rad(init.rot_offset_deg))
        pos = jnp.asarray(self.info.staging_pos) + init.pos_offset
        quat = quat_mul(rot, jnp.asarray(self.info.seat_quat))
        return pos, quat

    def _solve_ik(self, tcp_pos: jax.Array, tcp_quat: jax.Array, iters: int = 12) -> jax.Array:
        """Damped least-squares IK from the staging configuration (small offsets: ~5 iterations
        reach 1e-9 m; 12 leave margin)."""
        info = self.info

        def body(q, _):
            qpos = self._template.qpos.at[info.arm_qpos_adr].set(q)
            dyn = self.arm_dynamics(qpos, self._template.qvel)
            err = jnp.concatenate(
                [tcp_pos - dyn.tcp_pos, osc.orientation_error(tcp_quat, dyn.tcp_quat)]
            )
            jac = dyn.jac
            dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-8 * jnp.eye(6), err)
            return q + dq, None

        q, _ = jax.lax.scan(body, jnp.asarray(info.q_staging, jnp.float32), None, length=iters)
        return q

    def reset(
        self, key: jax.Array, init: InitialCondition | None = None, images: bool = True
    ) -> State:
        """Starts an episode at `init`, or at a random initial condition drawn from `key`.

        images=False (pixels mode): leave the camera images out of `obs`, for a caller that
        renders a whole batch at once (`BatchEnv`)."""
        return self._jit_reset(key, init, images=images)

    def _reset(self, key: jax.Array, init: InitialCondition | None, images: bool) -> State:
        key_init, key_next = jax.random.split(key)
        # the observation noise draws from a stream of its own: the start, and the restarts the
        # batch wrapper draws from `rng`, are the same whatever the obs mode and noise
        key_obs, key_noise = jax.random.split(jax.random.fold_in(key, 1))
        if init is None:
            init = self.sample_initial_condition(key_init)
        info = self.info
        panel_pos, panel_quat = self._panel_start(init)
        rot = osc.quat_to_mat(panel_quat)
        tcp_pos = panel_pos - rot[:, 2] * info.grasp_offset
        q_arm = self._solve_ik(tcp_pos, panel_quat)
        qpos = self._template.qpos.at[info.arm_qpos_adr].set(q_arm)
        pa = info.panel_qpos_adr
        qpos = qpos.at[pa : pa + 3].set(panel_pos).at[pa + 3 : pa + 7].set(panel_quat)
        m = self._world_model(init.friction)
        dyn = self.arm_dynamics(qpos, self._template.qvel)  # mjx.forward keeps qpos and qvel
        # the controller holds the start pose from the first instant, so the constraint forces
        # of this forward pass (the flange wrench of the state obs) are those of a held panel
        # rather than of an unactuated, falling arm; `step` sets its own torques every substep
        hold = osc.osc_torque(
            dyn,
            q_arm,
            jnp.zeros(ACTION_DIM),
            dyn.tcp_pos,
            dyn.tcp_quat,
            jnp.asarray(info.q_staging),
            jnp.ones(()),
            self.cfg.osc,
            info,
            self._gravity,
        )
        ctrl = self._step_template.ctrl.at[:ACTION_DIM].set(hold)
        data = mjx.forward(m, self._step_template.replace(qpos=qpos, ctrl=ctrl))
        attached = jnp.array(True)
        summary = self._summarise(data, dyn, attached)
        obs, privileged = self._observe(summary, data, dyn, key_noise)
        state_info = {
            "step": jnp.zeros((), jnp.int32),
            "attached": attached,
            "friction": init.friction,
            "init": init,
            "rng": key_next,
            "obs_rng": key_obs,
            "privileged": privileged,
            "terminated": jnp.zeros(()),
            "truncated": jnp.zeros(()),
            "diverged": jnp.zeros(()),
            "success": jnp.zeros(()),
        }
        zero = jnp.zeros(())
        metrics = self._metrics(summary, zero, zero)
        obs, metrics = self._render_into(obs, metrics, data.qpos, images)
        return State(
            data=data,
            obs=obs,
            reward=zero,
            done=zero,
            metrics=metrics,
            info=state_info,
        )

    # ------------------------------------------------------------------ step
    def _world_model(self, friction: jax.Array) -> mjx.Model:
        """The stepping model with this world's buck friction (vmapped model field)."""
        geom_friction = self._base_friction.at[self.info.buck_geoms, 0].set(friction)
        return self.step_model.replace(geom_friction=geom_friction)

    def _physics_substep(self, m: mjx.Model, d: mjx.Data, control) -> mjx.Data:
        """One 2 ms step with torques `control(arm_dynamics, data)` computed at the current state.

        JAX impl: MJX's own forward stages (exactly `mjx.step`), with the controller evaluated
        between the velocity and actuation stages, so kinematics, mass matrix and bias are
        computed once per substep. Other impls: the controller recomputes them with the JAX
        smooth functions (see `osc.arm_dynamics`), then the impl's `mjx.step` runs.
        """
        if self.cfg.impl != "jax":
            dyn = self.arm_dynamics(d.qpos, d.qvel)
            return mjx.step(m, d.replace(ctrl=control(dyn, d)))
        d = mjx.fwd_velocity(m, mjx.fwd_position(m, d))
        d = d.replace(ctrl=control(osc.arm_terms(m, d, self.info), d))
        d = mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d))
        # as in mjx.forward: without constraint rows the smooth acceleration is the answer
        d = mjx.solve(m, d) if d._impl.efc_J.size else d.replace(qacc=d.qacc_smooth)
        return mjx.euler(m, d)

    def step(self, state: State, action: jax.Array, images: bool = True) -> State:
        """One 10 Hz control step: target update, suction logic, 50 OSC+physics substeps.

        images=False: as in `reset`."""
        return self._jit_step(state, action, images=images)

    def _step(self, state: State, action: jax.Array, images: bool) -> State:
        c, info = self.cfg, self.info
        action = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        data = state.data
        dyn = self.arm_dynamics(data.qpos, data.qvel)

        # target pose from the *current* pose, kept inside the workspace box
        centre = jnp.asarray(info.staging_pos - info.insertion_axis * info.grasp_offset)
        lo = centre - c.workspace
        hi = centre + c.workspace
        target_pos = jnp.clip(dyn.tcp_pos + c.max_delta_pos * action[:3], lo, hi)
        target_quat = quat_mul(
            quat_from_rotvec(jnp.deg2rad(c.max_delta_rot_deg) * action[3:6]), dyn.tcp_quat
        )

        # suction: held while commanded and not torn off; a released cup re-grips only at its spot
        slip_pos, slip_rot = self._slip(data, dyn)
        within = (slip_pos < c.slip_limit) & (slip_rot < jnp.deg2rad(c.slip_limit_rot_deg))
        attached = (
            (action[6] > 0) & within & (state.info["attached"] | (slip_pos < c.capture_radius))
        )
        data = data.replace(eq_active=data.eq_active.at[info.suction_eq].set(attached))

        m = self._world_model(state.info["friction"])
        q_nom = jnp.asarray(info.q_staging)
        payload = attached.astype(jnp.float32)

        def control(dy: osc.ArmDynamics, d: mjx.Data) -> jax.Array:
            qa, va = d.qpos[info.arm_qpos_adr], d.qvel[info.arm_dof_adr]
            tau = osc.osc_torque(
                dy, qa, va, target_pos, target_quat, q_nom, payload, c.osc, info, self._gravity
            )
            return jnp.zeros_like(d.ctrl).at[:ACTION_DIM].set(tau)

        def substep(d, _):
            return self._physics_substep(m, d, control), None

        if c.impl == "warp":  # the bit is sticky: clear it, so it tells of this step only
            overflow = data._impl.overflow & ~self._iteration_bit
            data = data.replace(_impl=data._impl.replace(overflow=overflow))
        new_data, _ = jax.lax.scan(substep, data, None, length=c.n_substeps)

        finite = jnp.all(jnp.isfinite(new_data.qpos)) & jnp.all(jnp.isfinite(new_data.qvel))
        diverged = ~finite | (jnp.max(jnp.abs(jnp.nan_to_num(new_data.qvel))) > c.max_qvel)
        # a diverged world keeps its last finite state (then the batch wrapper resets it), so no
        # NaN ever reaches an observation, a reward or the replay buffer
        new_data = mjx_data.where_data(diverged, data, new_data)
        new_dyn = self.arm_dynamics(new_data.qpos, new_data.qvel)
        summary = self._summarise(new_data, new_dyn, attached)
        success = summary["success"] & ~diverged
        dropped = summary["dropped"] & ~diverged
        terminated = success | dropped
        step_count = state.info["step"] + 1
        truncated = ~terminated & ((step_count >= c.horizon) | diverged)
        reward = success.astype(jnp.float32)
        f32 = lambda x: x.astype(jnp.float32)
        key_obs, key_noise = jax.random.split(state.info["obs_rng"])
        obs, privileged = self._observe(summary, new_data, new_dyn, key_noise)
        obs = {k: jnp.where(diverged, state.obs[k], v) for k, v in obs.items()}
        new_info = {
            **state.info,
            "step": step_count,
            "attached": attached,
            "obs_rng": key_obs,
            "privileged": jnp.where(diverged, state.info["privileged"], privileged),
            "terminated": f32(terminated),
            "truncated": f32(truncated),
            "diverged": f32(diverged),
            "success": f32(success),
        }
        # (a diverged world's data is its last finite state, so its images are those too)
        at_limit = None
        if c.impl == "warp":
            at_limit = f32(jnp.any((new_data._impl.overflow & self._iteration_bit) != 0))
        metrics = self._metrics(summary, f32(diverged), at_limit)
        obs, metrics = self._render_into(obs, metrics, new_data.qpos, images)
        return State(
            data=new_data,
            obs=obs,
            reward=reward,
            done=f32(terminated | truncated),
            metrics=metrics,
            info=new_info,
        )

    # ------------------------------------------------------------------ observation & task state
    def _slip(self, data: mjx.Data, dyn: osc.ArmDynamics) -> tuple[jax.Array, jax.Array]:
        """Displacement (m) and rotation (rad) of the panel from its spot on the cup."""
        info = self.info
        pa = info.panel_qpos_adr
        rot = osc.quat_to_mat(dyn.tcp_quat)
        expected = dyn.tcp_pos + rot[:, 2] * info.grasp_offset
        slip_pos = jnp.linalg.norm(data.qpos[pa : pa + 3] - expected)
        rel = quat_mul(data.qpos[pa + 3 : pa + 7], quat_conj(dyn.tcp_quat))
        slip_rot = jnp.linalg.norm(quat_to_rotvec(rel))
        return slip_pos, slip_rot

    def _summarise(self, data: mjx.Data, dyn: osc.ArmDynamics, attached: jax.Array) -> dict:
        """Task quantities shared by observation, reward and metrics."""
        c, info = self.cfg, self.info
        pa, va = info.panel_qpos_adr, info.panel_dof_adr
        pos = data.qpos[pa : pa + 3]
        quat = data.qpos[pa + 3 : pa + 7]
        quat = quat / jnp.linalg.norm(quat)
        seat_pos, seat_quat = jnp.asarray(info.seat_pos), jnp.asarray(info.seat_quat)
        axis = jnp.asarray(info.insertion_axis)
        pos_err = pos - seat_pos
        axial = jnp.dot(pos_err, axis)
        lateral = jnp.linalg.norm(pos_err - axial * axis)
        rot_err = quat_to_rotvec(quat_mul(quat, quat_conj(seat_quat)))
        # free joint: linear velocity in world frame, angular velocity in the body frame
        lin_vel = data.qvel[va : va + 3]
        ang_vel = osc.quat_to_mat(quat) @ data.qvel[va + 3 : va + 6]
        slip_pos, slip_rot = self._slip(data, dyn)
        surface_force, penetration = mjx_data.contact_summary(data, info)
        success = is_success(c, pos_err, quat, seat_quat, lin_vel)
        return {
            "pos_err": pos_err,
            "rot_err": rot_err,
            "lin_vel": lin_vel,
            "ang_vel": ang_vel,
            "depth": info.panel_half_size[2] * 2 + axial,
            "lateral": lateral,
            "angle": jnp.linalg.norm(rot_err),
            "slip_pos": slip_pos,
            "slip_rot": slip_rot,
            "surface_force": surface_force,
            "penetration": penetration,
            "attached": attached,
            "success": success,
            "dropped": pos[2] < seat_pos[2] - c.drop_height,
        }

    def _render_into(
        self, obs: dict, metrics: dict, qpos: jax.Array, images: bool
    ) -> tuple[dict, dict]:
        """Pixels mode: the camera images into `obs`, and `env/render_full` (1 where they needed
        every geom, 0 where culling applied) into `metrics`. images=False leaves both to a
        caller that renders the batch at once (the flag is then 0 until it does; `BatchEnv`
        under vmap sets it to its one decision for the batch)."""
        if self.renderer is None:
            return obs, metrics
        full = jnp.zeros((), bool)
        if images:
            frames, full = self.render_world(qpos)
            obs = {**obs, **frames}
        return obs, {**metrics, "env/render_full": full.astype(jnp.float32)}

    def flange_wrench(self, data: mjx.Data, dyn: osc.ArmDynamics) -> jax.Array:
        """(6,) force (N) and torque (N m, about the suction face), world frame: the wrench the
        held panel (and whatever it touches) exerts on the arm at the suction face, as the iiwa
        estimates it from its joint-torque sensors, F = (J J^T)^-1 J tau_ext.

        tau_ext is the arm's constraint torque `qfrc_constraint` (per world under either impl):
        the suction weld's reaction (a wrench on the gripper body, so in the range of J^T and
        recovered exactly), plus a joint-limit torque where a limit is reached. J (6, 7) is the
        suction face's Jacobian. Holding the panel still in free space it reads m g down. The
        stepped data's constraint torque is that of the last substep (2 ms old), as a sensor
        sample would be."""
        tau = data.qfrc_constraint[self.info.arm_dof_adr]
        jac = dyn.jac
        return jnp.linalg.solve(jac @ jac.T, jac @ tau)

    def _observe(
        self, s: dict, data: mjx.Data, dyn: osc.ArmDynamics, key: jax.Array
    ) -> tuple[dict[str, jax.Array], jax.Array]:
        """The vector observations of this obs_mode (images: _render_into), and the privileged
        vector (PRIVILEGED_DIM,) the installer reads whatever the mode. `key` draws the state
        mode's pose-estimate noise."""
        info, c = self.info, self.cfg
        proprio = jnp.concatenate(
            [
                data.qpos[info.arm_qpos_adr],
                data.qvel[info.arm_dof_adr],
                dyn.tcp_pos,
                s["attached"].astype(jnp.float32)[None],
            ]
        )
        rot = osc.quat_to_mat(dyn.tcp_quat)
        slip_vec = data.qpos[info.panel_qpos_adr : info.panel_qpos_adr + 3] - (
            dyn.tcp_pos + rot[:, 2] * info.grasp_offset
        )
        rel = quat_mul(
            data.qpos[info.panel_qpos_adr + 3 : info.panel_qpos_adr + 7],
            quat_conj(dyn.tcp_quat),
        )
        privileged = jnp.concatenate(
            [
                proprio,
                pose_features(s["pos_err"], s["rot_err"]),
                s["lin_vel"],
                s["ang_vel"],
                slip_vec * 100.0,
                quat_to_rotvec(rel) * (180.0 / jnp.pi) / 5.0,
                jnp.log1p(s["surface_force"] / 10.0),  # per buck surface, compressed
            ]
        ).astype(jnp.float32)
        obs = {"proprio": proprio.astype(jnp.float32)}
        if c.obs_mode == "privileged":
            obs["privileged"] = privileged
        elif c.obs_mode == "state":
            # the pose a vision system would estimate: i.i.d. Gaussian error per axis, per step
            key_pos, key_rot = jax.random.split(key)
            pos = s["pos_err"] + c.pose_noise_pos * jax.random.normal(key_pos, (3,))
            rot_err = s["rot_err"] + jnp.deg2rad(c.pose_noise_rot_deg) * jax.random.normal(
                key_rot, (3,)
            )
            wrench = wrench_features(self.flange_wrench(data, dyn))
            state = jnp.concatenate([proprio, pose_features(pos, rot_err), wrench])
            obs["state"] = state.astype(jnp.float32)
        return obs, privileged

    def _metrics(
        self, s: dict, diverged: jax.Array, at_limit: jax.Array | None
    ) -> dict[str, jax.Array]:
        out = {
            "env/insertion_depth": s["depth"],
            "env/lateral_error": s["lateral"],
            "env/angular_error_deg": jnp.rad2deg(s["angle"]),
            "env/max_contact_force": jnp.max(s["surface_force"]),
            "env/max_penetration": s["penetration"],
            "env/suction_slip": s["slip_pos"],
            "env/suction_slip_deg": jnp.rad2deg(s["slip_rot"]),
            "env/suction_on": s["attached"].astype(jnp.float32),
            "env/success": s["success"].astype(jnp.float32),
            "env/diverged": diverged,
        }
        if self.cfg.impl == "warp":  # MJX's JAX solver does not report whether it converged
            out["env/solver_iteration_limit"] = at_limit
        return out


def is_success(
    cfg: EnvConfig, pos_err: jax.Array, quat: jax.Array, seat_quat: jax.Array, lin_vel: jax.Array
) -> jax.Array:
    """The success test (Table 1): the panel centre within `success_pos_tol` of the seat, the
    cosine of its rotation angle from the seat above `success_cos`, and its centre slower than
    `success_speed`. For unit quaternions |<q, q_seat>| = cos(theta / 2), so the angle's cosine
    is cos(theta) = 2 <q, q_seat>^2 - 1 (0.95: 18.2 deg)."""
    cos_angle = 2.0 * jnp.dot(quat, seat_quat) ** 2 - 1.0
    return (
        (jnp.linalg.norm(pos_err) < cfg.success_pos_tol)
        & (cos_angle > cfg.success_cos)
        & (jnp.linalg.norm(lin_vel) < cfg.success_speed)
    )


def pose_features(pos_err: jax.Array, rot_err: jax.Array) -> jax.Array:
    """(6,) pose error to the seat as observed: cm (errors of a few mm become O(0.1-1)) and the
    rotation vector in units of 5 deg."""
    return jnp.concatenate([pos_err * 100.0, rot_err * (180.0 / jnp.pi) / 5.0])


def wrench_features(wrench: jax.Array) -> jax.Array:
    """(6,) [force, torque] -> sign-preserving log1p(|x| / scale): O(1) from a few N to ~1 kN."""
    scale = jnp.array([WRENCH_FORCE_SCALE] * 3 + [WRENCH_TORQUE_SCALE] * 3)
    return jnp.sign(wrench) * jnp.log1p(jnp.abs(wrench) / scale)


def make_mj_data(env: WindowInsertionEnv, state: State) -> mujoco.MjData:
    """A MuJoCo C copy of one world (for viewers, rendering and reference checks)."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(state.data.qpos)
    d.qvel[:] = np.asarray(state.data.qvel)
    d.eq_active[:] = np.asarray(state.data.eq_active)
    mujoco.mj_forward(env.mj_model, d)
    return d
