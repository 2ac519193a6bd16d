"""The window-installation scene: MJCF from `assets/`, buck geometry from the configured clearance.

Everything here runs once on the host with MuJoCo C, when an environment is built. The jittable
parts (`window_insertion.py`, `osc.py`) only read the compiled model and the static `SceneInfo`.

Clearance convention (used everywhere in iil_jax): the rough opening is the panel plus
`clearance` in each in-plane direction, i.e. an opening of (0.5 + c) m x (0.5 + c) m for the
0.5 m panel, or c / 2 per side when the panel is centred. The default c = 2 mm.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from iil_jax import resources

ASSETS_DIR = resources.assets_dir()  # the checkout's assets/, shipped as iil_jax.assets
SCENE_XML = ASSETS_DIR / "window_scene.xml"

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
BUCK_SURFACES = ("buck_left", "buck_right", "buck_head", "buck_sill", "buck_stop")
# Width of the jamb boards around the opening, and thickness of the back stop (m).
JAMB_WIDTH = 0.04 * 2
STOP_THICKNESS = 0.02
# x of the buck's front face (world): the seated suction face sits here. Chosen so that the elbow
# stays well inside joint 4's +-120 deg range over the whole stroke.
BUCK_FRONT_X = 0.80
OPENING_CENTRE_Z = 0.6
# Side camera (see `_set_side_camera`): a close-up of the left jamb's inner edge, the one place
# where a 1 mm gap can be resolved at 128 x 128. At 0.14 m with a 20 deg field of view a pixel
# spans 0.39 mm there, so the nominal 1 mm gap per side is ~2.6 pixels wide. It looks along the
# insertion axis, the only direction that sees into the slot between panel edge and jamb, from
# 3 mm outside the edge: the panel's side face then shows as a band whose width tells the
# remaining distance to the buck, and once the panel is in, the rays through the gap reach the
# dark stop, so the gap reads as a dark line between glass and jamb.
SIDE_CAM_DISTANCE = 0.14  # m in front of the buck's front face
SIDE_CAM_OUTSET = 0.003  # m outside the opening's edge
SIDE_CAM_FOVY = 20.0  # deg
PANEL_HALF_WIDTH = 0.25  # the 0.5 m x 0.5 m panel (in-plane half extents)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Physical parameters of the workcell. Units: m, kg, s."""

    clearance: float = (
        0.002  # opening minus panel, in each in-plane direction (total, not per side)
    )
    panel_mass: float = 6.0  # a 0.5 m x 0.5 m double-glazed unit with its frame
    panel_thickness: float = 0.06  # also the jamb depth: a seated panel sits flush with the wall
    staging_gap: float = 0.05  # panel's leading face to the buck's front face at the staging pose:
    # more than the 44 mm a corner leads the face at 5 deg yaw and pitch plus the 5 mm offset, so
    # no random start begins inside the buck (EnvConfig.validate checks it against the noise)
    timestep: float = 0.002  # 500 Hz physics and OSC
    solver_iterations: int = 8  # Newton; 1 iteration tunnels, CG diverges (measured)
    ls_iterations: int = 16
    contact_timeconst: float = 0.004  # solref[0] of panel/buck contacts: twice the timestep
    suction_timeconst: float = 0.008  # solref[0] of the suction weld: sets the cup's compliance

    def validate(self) -> None:
        checks = {
            "clearance": 0.0 < self.clearance < 0.05,
            "panel_mass": 0.0 < self.panel_mass <= 12.0,
            "panel_thickness": 0.01 <= self.panel_thickness <= 0.12,
            "staging_gap": 0.0 < self.staging_gap <= 0.2,
            "timestep": 0.0 < self.timestep <= 0.005,
            "solver_iterations": self.solver_iterations >= 1,
            "ls_iterations": self.ls_iterations >= 1,
            "contact_timeconst": self.contact_timeconst >= 2 * self.timestep,
            "suction_timeconst": self.suction_timeconst >= 2 * self.timestep,
        }
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"env.scene.{key}={getattr(self, key)!r} is out of range")


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static facts about the compiled scene, read by the jitted env (numpy arrays, not traced)."""

    arm_qpos_adr: np.ndarray  # (7,) qpos indices of the arm joints
    arm_dof_adr: np.ndarray  # (7,) dof indices of the arm joints
    panel_qpos_adr: int  # first qpos index of the panel's free joint (pos 3, quat 4)
    panel_dof_adr: int  # first dof index of the panel's free joint (lin vel 3, ang vel 3)
    tcp_site: int  # suction face
    gripper_body: int
    panel_body: int
    panel_geom: int
    buck_geoms: np.ndarray  # (5,) ids of BUCK_SURFACES
    suction_eq: int
    torque_limit: np.ndarray  # (7,) N m
    joint_range: np.ndarray  # (7, 2) rad
    panel_half_size: np.ndarray  # (3,) panel box half extents, local z = thickness
    grasp_offset: float  # panel centre along the tool z axis from the tcp (m)
    panel_mass: float
    seat_pos: np.ndarray  # (3,) panel centre when seated
    seat_quat: np.ndarray  # (4,) panel orientation when seated (w, x, y, z)
    staging_pos: np.ndarray  # (3,) panel centre at the nominal pre-insertion pose
    insertion_axis: np.ndarray  # (3,) unit vector, world frame
    q_staging: np.ndarray  # (7,) arm configuration holding the panel at the staging pose
    opening_half: float  # half width (= half height) of the rough opening
    clearance: float


def _set_buck(spec: mujoco.MjSpec, cfg: SceneConfig) -> None:
    """Rebuilds the buck_* boxes (in the buck body frame, at the seated panel centre)."""
    half_panel = PANEL_HALF_WIDTH
    a = half_panel + cfg.clearance / 2.0  # opening half width
    half_depth = cfg.panel_thickness / 2.0
    wj = JAMB_WIDTH / 2.0
    outer = a + 2 * wj
    boxes = {
        "buck_left": ([0.0, -(a + wj), 0.0], [half_depth, wj, outer]),
        "buck_right": ([0.0, a + wj, 0.0], [half_depth, wj, outer]),
        "buck_head": ([0.0, 0.0, a + wj], [half_depth, a, wj]),
        "buck_sill": ([0.0, 0.0, -(a + wj)], [half_depth, a, wj]),
        "buck_stop": (
            [half_depth + STOP_THICKNESS / 2, 0.0, 0.0],
            [STOP_THICKNESS / 2, outer, outer],
        ),
    }
    for name, (pos, size) in boxes.items():
        geom = spec.geom(name)
        geom.pos = pos
        geom.size = size
        geom.solref = [cfg.contact_timeconst, 1.0]


def _set_side_camera(spec: mujoco.MjSpec, cfg: SceneConfig) -> None:
    """Aims the fixed `side` camera at the midpoint of the left jamb's inner front edge."""
    target = np.array([BUCK_FRONT_X, -(PANEL_HALF_WIDTH + cfg.clearance / 2.0), OPENING_CENTRE_Z])
    pos = target + np.array([-SIDE_CAM_DISTANCE, -SIDE_CAM_OUTSET, 0.0])
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    cam = spec.camera("side")
    cam.pos = pos
    # MuJoCo cameras look along -z of their frame with x right and y up
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = np.concatenate([right, up])
    cam.fovy = SIDE_CAM_FOVY


def build_spec(cfg: SceneConfig) -> mujoco.MjSpec:
    """Loads the MJCF and applies `cfg`. Returns an uncompiled spec (callers may edit further)."""
    cfg.validate()
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.option.timestep = cfg.timestep
    spec.option.iterations = cfg.solver_iterations
    spec.option.ls_iterations = cfg.ls_iterations
    panel = spec.geom("window")
    panel.size = [0.25, 0.25, cfg.panel_thickness / 2.0]
    panel.mass = cfg.panel_mass
    panel.solref = [cfg.contact_timeconst, 1.0]
    # the seated panel sits flush with the buck's front face: move the buck so that its front face
    # stays at the suction face's seated position whatever the thickness
    buck = spec.body("buck")
    buck.pos = [BUCK_FRONT_X + cfg.panel_thickness / 2.0, 0.0, OPENING_CENTRE_Z]
    spec.body("window").pos = buck.pos
    weld = spec.equality("suction")
    data = np.array(weld.data)
    data[5] = 0.1 + cfg.panel_thickness / 2.0  # relpose z: tcp (0.1 beyond flange) to centre
    weld.data = data
    weld.solref = [cfg.suction_timeconst, 1.0]
    _set_buck(spec, cfg)
    _set_side_camera(spec, cfg)
    return spec


def build_arm(cfg: SceneConfig | None = None) -> mujoco.MjModel:
    """The arm alone (no panel, buck, suction weld or cameras), for the controller's dynamics.

    The panel is a free body, its own kinematic tree, so the arm's rows of the mass matrix and
    bias forces do not depend on it: this model gives the same arm terms as the full scene with
    7 dofs instead of 13 and fewer bodies and geoms to move. Arm joints, dofs, the `tcp` site and
    the `gripper` body keep the full model's indices (the arm comes first in the MJCF)."""
    spec = build_spec(cfg or SceneConfig())
    spec.delete(spec.equality("suction"))
    for body in ("window", "buck"):
        spec.delete(spec.body(body))
    for cam in list(spec.cameras):
        spec.delete(cam)
    return spec.compile()


def _solve_ik(
    m: mujoco.MjModel, info_partial: dict, pos: np.ndarray, quat: np.ndarray, q_seed: np.ndarray
) -> np.ndarray:
    """Damped least squares IK of the tcp on MuJoCo C (host only, used once per scene)."""
    d = mujoco.MjData(m)
    qadr, dadr, sid = info_partial["arm_qpos_adr"], info_partial["arm_dof_adr"], info_partial["tcp"]
    q = q_seed.copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(300):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        cur = np.zeros(4)
        mujoco.mju_mat2Quat(cur, d.site_xmat[sid])
        err_r = np.zeros(3)
        mujoco.mju_subQuat(err_r, quat, cur)
        err = np.concatenate([pos - d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3) @ err_r])
        if np.linalg.norm(err) < 1e-10:
            break
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        jac = np.vstack([jp, jr])[:, dadr]
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
        null = np.eye(7) - np.linalg.pinv(jac) @ jac
        q = q + dq + null @ (0.1 * (q_seed - q))
    else:
        raise RuntimeError(f"staging IK did not converge (residual {np.linalg.norm(err):.2e})")
    return q


def build(cfg: SceneConfig | None = None) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiles the scene and computes its static facts, including the staging configuration."""
    cfg = cfg or SceneConfig()
    m = build_spec(cfg).compile()
    name = lambda kind, n: mujoco.mj_name2id(m, kind, n)
    jnt_ids = [name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]
    panel_jnt = name(mujoco.mjtObj.mjOBJ_JOINT, "window")
    buck_body = name(mujoco.mjtObj.mjOBJ_BODY, "buck")
    seat_quat = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])  # local z -> world +x
    seat_pos = m.body_pos[buck_body].copy()
    insertion_axis = np.array([1.0, 0.0, 0.0])
    half = np.array([PANEL_HALF_WIDTH, PANEL_HALF_WIDTH, cfg.panel_thickness / 2.0])
    staging_pos = seat_pos - insertion_axis * (cfg.panel_thickness + cfg.staging_gap)
    grasp_offset = cfg.panel_thickness / 2.0
    partial = {
        "arm_qpos_adr": m.jnt_qposadr[jnt_ids],
        "arm_dof_adr": m.jnt_dofadr[jnt_ids],
        "tcp": name(mujoco.mjtObj.mjOBJ_SITE, "tcp"),
    }
    q_seed = np.array([0.0, 0.26, 0.0, -1.74, 0.0, -0.43, 0.0])  # elbow up, wrist level
    q_staging = _solve_ik(
        m, partial, staging_pos - insertion_axis * grasp_offset, seat_quat, q_seed
    )
    act_lim = m.actuator_ctrlrange[:, 1].copy()
    info = SceneInfo(
        arm_qpos_adr=np.asarray(partial["arm_qpos_adr"]),
        arm_dof_adr=np.asarray(partial["arm_dof_adr"]),
        panel_qpos_adr=int(m.jnt_qposadr[panel_jnt]),
        panel_dof_adr=int(m.jnt_dofadr[panel_jnt]),
        tcp_site=int(partial["tcp"]),
        gripper_body=name(mujoco.mjtObj.mjOBJ_BODY, "gripper"),
        panel_body=name(mujoco.mjtObj.mjOBJ_BODY, "window"),
        panel_geom=name(mujoco.mjtObj.mjOBJ_GEOM, "window"),
        buck_geoms=np.array([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in BUCK_SURFACES]),
        suction_eq=name(mujoco.mjtObj.mjOBJ_EQUALITY, "suction"),
        torque_limit=act_lim,
        joint_range=m.jnt_range[jnt_ids].copy(),
        panel_half_size=half,
        grasp_offset=grasp_offset,
        panel_mass=float(cfg.panel_mass),
        seat_pos=seat_pos,
        seat_quat=seat_quat,
        staging_pos=staging_pos,
        insertion_axis=insertion_axis,
        q_staging=q_staging,
        opening_half=0.25 + cfg.clearance / 2.0,
        clearance=cfg.clearance,
    )
    return m, info
