"""Takeover predicates and hazards on hand-made cues: each fires where it should and only there."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.envs import PRIVILEGED_DIM, InitialCondition
from iil_jax.envs.osc import quat_conj, quat_mul, quat_to_rotvec
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.config import InstallerConfig
from iil_jax.installer.perception import Cues

CFG = InstallerConfig()
STAGING_X = -0.09  # panel centre x error 30 mm before the buck face, approaching (60 mm jamb)


@pytest.fixture(scope="module")
def geom(env):
    return perception.Geometry.from_env(env)


def cues(x=STAGING_X, lateral=(0.0, 0.0), rot_deg=(0.0, 0.0, 0.0), force=(0, 0, 0, 0, 0), **kw):
    """Cues of one world: panel centre error (x, *lateral) m, rotation error in degrees."""
    base = {
        "tcp_pos": jnp.zeros(3),
        "suction": jnp.ones(()),
        "pos_err": jnp.array([x, *lateral], jnp.float32),
        "rot_err": jnp.deg2rad(jnp.array(rot_deg, jnp.float32)),
        "lin_vel": jnp.zeros(3),
        "ang_vel": jnp.zeros(3),
        "slip": jnp.zeros(3),
        "slip_rot": jnp.zeros(3),
        "surface_force": jnp.array(force, jnp.float32),
    }
    base.update({k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})
    return Cues(**base)


def depth_x(depth):
    """pos_err x of a panel whose leading face is `depth` m into the opening."""
    return depth - 0.06


def feed(geom, seq, cfg=CFG):
    """Watch memory after recording the cues of `seq` in order (the first one at reset)."""
    mem = P.init_memory(cfg, geom, seq[0])
    for c in seq[1:]:
        mem = P.update_memory(cfg, geom, mem, c)
    return mem


# ----------------------------------------------------------------------------- config


def test_default_config_validates():
    CFG.validate()


@pytest.mark.parametrize(
    "key, value",
    [
        ("stall_window", 1),
        ("contact_force", 0.0),
        ("wedge_imbalance", 1.5),
        ("min_takeover_steps", 0),
        ("aim_decay", 2.0),
        ("entry_tolerance", -1e-3),
        ("max_reinsertions", 2.5),
    ],
)
def test_invalid_config_names_the_key(key, value):
    with pytest.raises(ValueError, match=f"installer.{key}"):
        dataclasses.replace(CFG, **{key: value}).validate()


# ----------------------------------------------------------------------------- geometry & decoding


def test_clearance_overlap_geometry(geom):
    half_gap = geom.opening_half - geom.half_width  # 1 mm per side
    centred = perception.clearance_overlap(geom, jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_allclose(centred, -half_gap, atol=1e-7)
    roll = np.deg2rad(1.0)
    rolled = perception.clearance_overlap(geom, jnp.zeros(3), jnp.array([roll, 0.0, 0.0]))
    expect = geom.half_width * (np.cos(roll) + np.sin(roll)) - geom.opening_half
    np.testing.assert_allclose(rolled, expect, atol=1e-7)  # 1 deg of roll: 3.4 mm too wide
    # a tilted panel's foremost corner leads its face by w/2 sin(yaw)
    c = cues(x=depth_x(-0.03), rot_deg=(0, 0, 5))
    np.testing.assert_allclose(
        perception.leading_depth(geom, c), -0.03 + 0.25 * np.sin(np.deg2rad(5)), atol=2e-4
    )


def test_privileged_vector_decodes_to_the_true_task_state(env, jit_env):
    """The installer's cues come from state.info['privileged'] in every obs mode: here the
    default 'state' mode, whose observation has neither the exact pose nor the contact forces."""
    reset, step = jit_env
    init = InitialCondition.make(pos_offset=(0.001, -0.002, 0.003), rot_offset_deg=(1, -2, 3))
    state = step(reset(jax.random.key(0), init), jnp.array([0.2, 0, 0, 0, 0, 0, 1.0]))
    assert "privileged" not in state.obs and state.info["privileged"].shape == (PRIVILEGED_DIM,)
    c = perception.observe(state)
    chex.assert_trees_all_equal(c, perception.cues_from_privileged(state.info["privileged"]))
    pa = env.info.panel_qpos_adr
    np.testing.assert_allclose(
        c.pos_err, state.data.qpos[pa : pa + 3] - env.info.seat_pos, atol=1e-6
    )
    rot = quat_to_rotvec(quat_mul(state.data.qpos[pa + 3 : pa + 7], quat_conj(env.info.seat_quat)))
    np.testing.assert_allclose(c.rot_err, rot, atol=1e-5)
    np.testing.assert_allclose(
        c.depth(perception.Geometry.from_env(env)), state.metrics["env/insertion_depth"], atol=1e-6
    )
    np.testing.assert_allclose(
        jnp.max(c.surface_force), state.metrics["env/max_contact_force"], rtol=1e-4, atol=1e-3
    )
    np.testing.assert_allclose(
        jnp.linalg.norm(c.slip), state.metrics["env/suction_slip"], rtol=1e-4, atol=1e-7
    )
    np.testing.assert_allclose(c.tcp_pos, state.obs["proprio"][14:17])
    assert float(c.suction) == 1.0
    # a batch (leading axis) decodes world by world
    start = reset(jax.random.key(0), init)
    both = jnp.stack([start.info["privileged"], state.info["privileged"]])
    batch = perception.observe(state.replace(info={**state.info, "privileged": both}))
    want = jax.tree.map(lambda *x: jnp.stack(x), perception.observe(start), c)
    chex.assert_trees_all_equal(batch, want)


# ----------------------------------------------------------------------------- predicates


def test_clearance_loss(geom):
    driven = {"lin_vel": (0.1, 0.0, 0.0)}  # 10 mm a step toward the buck
    fires = [
        cues(x=depth_x(0.0), lateral=(0.002, 0.0), **driven),  # at the face, 2 mm off
        cues(x=depth_x(-0.002), rot_deg=(2, 0, 0), **driven),  # 2 deg of roll 2 mm before it
        cues(x=depth_x(0.03), rot_deg=(0, 0, 7), **driven),  # yawed 7 deg mid-depth
        cues(lateral=(0.005, 0.005), rot_deg=(5, 5, 5), **driven),  # worst start, driven in
    ]
    quiet = [
        cues(x=depth_x(0.0), lateral=(0.0005, 0.0), **driven),
        cues(lateral=(0.002, 0.0), **driven),  # 2 mm off, 30 mm away: correctable on the way
        cues(x=depth_x(-0.002), rot_deg=(0.2, 0, 0), **driven),
        cues(x=depth_x(0.03), rot_deg=(0, 0, 2), **driven),  # self-aligns when pushed
        cues(x=0.0, lateral=(0.001, 0.0), **driven),  # seated
        # skewed, but pushed as carefully as the demonstrator does (<= 0.06 m/s): not forced
        cues(x=depth_x(0.0), lateral=(0.002, 0.0), lin_vel=(0.05, 0.0, 0.0)),
        cues(x=depth_x(0.03), rot_deg=(0, 0, 7)),  # at rest
    ]
    assert all(bool(P.clearance_loss(CFG, geom, c)) for c in fires)
    assert not any(bool(P.clearance_loss(CFG, geom, c)) for c in quiet)
    anyspeed = dataclasses.replace(CFG, approach_speed=0.0)
    assert bool(P.clearance_loss(anyspeed, geom, quiet[-1]))


def test_stall_needs_contact_over_the_window_and_no_progress(geom):
    w = CFG.stall_window
    jammed = cues(x=depth_x(0.02), force=(60, 0, 0, 0, 0))
    mem = feed(geom, [jammed] * (w + 1))
    assert bool(P.stall(CFG, geom, jammed, mem))
    # one step short of a full window in contact: not yet
    short = feed(geom, [cues(x=depth_x(0.02))] + [jammed] * (w - 1))
    assert not bool(P.stall(CFG, geom, jammed, short))
    # progressing 1 mm per step in contact
    moving = [cues(x=depth_x(0.02 + 0.001 * i), force=(60, 0, 0, 0, 0)) for i in range(w + 1)]
    assert not bool(P.stall(CFG, geom, moving[-1], feed(geom, moving)))
    # not moving but free (the agent pausing before the buck)
    free = cues(x=depth_x(-0.01))
    assert not bool(P.stall(CFG, geom, free, feed(geom, [free] * (w + 1))))
    # seated against the stop
    seated = cues(x=0.0, force=(0, 0, 0, 0, 80))
    assert not bool(P.stall(CFG, geom, seated, feed(geom, [seated] * (w + 1))))


def test_idle_stall_needs_no_contact_only_time_without_new_depth(geom):
    cfg = dataclasses.replace(CFG, idle_window=30)
    hover = cues(x=depth_x(-0.01))  # hovering before the buck, untouched
    assert not bool(P.stall(cfg, geom, hover, feed(geom, [hover] * 30, cfg)))
    assert bool(P.stall(cfg, geom, hover, feed(geom, [hover] * 31, cfg)))  # 30 steps idle
    off = dataclasses.replace(CFG, idle_window=0)
    assert not bool(P.stall(off, geom, hover, feed(geom, [hover] * 31, off)))  # 0: off
    # creeping 1 mm a step: a new 2 mm of depth every other step resets the clock
    creep = [cues(x=depth_x(-0.04 + 0.001 * i)) for i in range(40)]
    assert not bool(P.stall(cfg, geom, creep[-1], feed(geom, creep, cfg)))


def test_asymmetric_wedge(geom):
    inside = depth_x(0.025)
    fires = [
        cues(x=inside, rot_deg=(0, 0, 1.0), force=(120, 0, 0, 0, 0)),  # one jamb, tilted
        cues(x=inside, rot_deg=(0, 0, 3.0), force=(60, 55, 0, 0, 0)),  # diagonal pair, 3 deg
        cues(x=inside, rot_deg=(0, 2.0, 0), force=(0, 0, 10, 110, 0)),  # pitched onto the sill
    ]
    quiet = [
        cues(x=inside, rot_deg=(0, 0, 0.2), force=(120, 0, 0, 0, 0)),  # square, pressed sideways
        cues(x=inside, rot_deg=(0, 0, 3.0), force=(10, 5, 0, 0, 0)),  # tilted, hardly loaded
        cues(x=inside, rot_deg=(0, 0, 3.0), force=(40, 45, 0, 0, 0)),  # a soft bind, backed off
        cues(x=depth_x(-0.005), rot_deg=(0, 0, 3.0), force=(120, 0, 0, 0, 0)),  # on the face
        cues(x=0.0, rot_deg=(0, 0, 3.0), force=(120, 0, 0, 0, 200)),  # seated
    ]
    assert all(bool(P.asymmetric_wedge(CFG, geom, c)) for c in fires)
    assert not any(bool(P.asymmetric_wedge(CFG, geom, c)) for c in quiet)


def test_unstable_suction():
    fires = [
        cues(slip=(0.0, 0.0, -0.003)),
        cues(slip_rot=(0.0, np.deg2rad(3.0), 0.0)),
        cues(suction=0.0),
    ]
    quiet = [cues(slip=(0.0, 0.0, -0.001)), cues(slip_rot=(0.0, np.deg2rad(1.0), 0.0))]
    assert all(bool(P.unstable_suction(CFG, c)) for c in fires)
    assert not any(bool(P.unstable_suction(CFG, c)) for c in quiet)


def test_repeated_reinsertion_counts_re_entries(geom):
    out, inn = cues(x=depth_x(-0.01)), cues(x=depth_x(0.02))
    three = [out] + [inn, out] * CFG.max_reinsertions  # first entry + (max - 1) re-entries
    assert not bool(P.repeated_reinsertion(CFG, feed(geom, three)))
    four = [*three, inn]
    assert bool(P.repeated_reinsertion(CFG, feed(geom, four)))
    # lingering inside is one entry, however long
    assert not bool(P.repeated_reinsertion(CFG, feed(geom, [out] + [inn] * 20)))


def test_evaluate_names_every_predicate_and_jits_once(geom):
    fn = jax.jit(chex.assert_max_traces(lambda c, m: P.evaluate(CFG, geom, c, m), n=1))
    calm = cues()
    mem = feed(geom, [calm, calm])
    quiet = fn(calm, mem)
    assert set(quiet) == set(P.PREDICATES)
    assert not any(bool(v) for v in quiet.values())
    loud = fn(cues(x=depth_x(0.0), lateral=(0.003, 0.0), suction=0.0, lin_vel=(0.1, 0, 0)), mem)
    assert bool(loud["clearance_loss"]) and bool(loud["unstable_suction"])
    # batched (vmapped) over worlds as the sharing wrapper uses it
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), calm, cues(suction=0.0))
    mems = jax.tree.map(lambda a: jnp.stack([a, a]), mem)
    out = jax.vmap(lambda c, m: P.evaluate(CFG, geom, c, m))(both, mems)
    np.testing.assert_array_equal(out["unstable_suction"], [False, True])


def metrics(depth=0.02, force=0.0, angle=0.0, suction=1.0):
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return {
        "env/insertion_depth": f32(depth),
        "env/max_contact_force": f32(force),
        "env/angular_error_deg": f32(angle),
        "env/suction_on": f32(suction),
    }


def test_hazards():
    held = jnp.array(True)
    assert not any(bool(v) for v in P.hazards(CFG, metrics(force=80.0, angle=1.0), held).values())
    hit = P.hazards(CFG, metrics(force=400.0), held)
    assert bool(hit["excess_force"]) and not bool(hit["excess_wedge"])
    wedged = P.hazards(CFG, metrics(force=90.0, angle=6.0), held)
    assert bool(wedged["excess_wedge"]) and not bool(wedged["excess_force"])
    # tilted before the buck is no wedge
    assert not bool(
        P.hazards(CFG, metrics(depth=-0.01, force=90.0, angle=6.0), held)["excess_wedge"]
    )
    assert bool(P.hazards(CFG, metrics(suction=0.0), held)["suction_lost"])
    assert not bool(P.hazards(CFG, metrics(suction=0.0), jnp.array(False))["suction_lost"])
