"""The scripted expert: seats the panel, recovers from jams, picks its pivot side at random."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.data import replay
from iil_jax.envs import BatchEnv, InitialCondition
from iil_jax.installer import expert as E
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.config import HUMAN_AIM, InstallerConfig
from iil_jax.installer.rollouts import evaluate_expert, expert_rollout, init_carry
from tests.test_sharing import KinematicBatchEnv

STRAIGHT = jnp.array([0.4, 0, 0, 0, 0, 0, 1.0])  # a 10 mm/step push, no correction
DEG5 = np.deg2rad(5.0)  # one unit of rotation action


@pytest.fixture(scope="module")
def installer(env):
    return E.Installer.make(env)


@pytest.fixture(scope="module")
def act(installer):
    """The expert's jitted decision for one world (traced once for the whole module)."""
    fn = lambda s, k, m: E.expert_action(installer, s, k, m)
    return jax.jit(chex.assert_max_traces(fn, n=1))


def run_expert(installer, act, jit_env, init, steps, aim_rot_deg=(0, 0, 0), key=0):
    """Expert episode from a pinned start; returns (success, steps, phases, final memory)."""
    reset, step = jit_env
    state = reset(jax.random.key(0), init)
    mem = E.init_expert(installer, state, jax.random.key(1))
    mem = mem.replace(aim_rot=jnp.deg2rad(jnp.asarray(aim_rot_deg, jnp.float32)))
    keys = jax.random.split(jax.random.key(key), steps)
    phases = []
    for t in range(steps):
        action, mem = act(state, keys[t], mem)
        phases.append(int(mem.phase))
        state = step(state, action)
        chex.assert_tree_all_finite(action)
        if float(state.done):
            return bool(state.info["success"]), t + 1, phases, mem
    return False, steps, phases, mem


@pytest.mark.slow  # ~1.5 min on 2 CPU cores (a 120-step MJX rollout)
def test_expert_squares_up_and_seats_a_misaligned_start(installer, act, jit_env):
    init = InitialCondition.make(
        pos_offset=(0.004, -0.003, 0.002), rot_offset_deg=(3.0, -4.0, 4.5), friction=0.8
    )
    success, steps, phases, mem = run_expert(installer, act, jit_env, init, 60)
    assert success and steps <= 40
    assert int(mem.recoveries) == 0  # a perfect aim never jams
    assert phases.index(E.INSERT) > phases.index(E.ALIGN)  # square first, then push


def test_human_aim_jams_then_recovers_and_seats(installer, act, jit_env):
    """Aimed 4 deg off in yaw (as a human might), the panel binds mid-depth; the expert backs
    out, pivots, wiggles, re-squares (its aim improves after feeling the jam) and seats it."""
    success, _, phases, mem = run_expert(
        installer, act, jit_env, InitialCondition.make(friction=0.8), 150, aim_rot_deg=(0, 0, 4)
    )
    assert success
    assert int(mem.recoveries) >= 1
    for phase in (E.RETRACT, E.PIVOT, E.WIGGLE):
        assert phase in phases
    # retract -> pivot -> wiggle, in that order
    first = {p: phases.index(p) for p in (E.RETRACT, E.PIVOT, E.WIGGLE)}
    assert first[E.RETRACT] < first[E.PIVOT] < first[E.WIGGLE]


@pytest.fixture(scope="module")
def wedged(installer, jit_env):
    """Physically wedged states: 5 deg yawed panels pushed straight bind mid-depth. Each is the
    first step on which the jamb pair carries the hazard's load (`wedge_force`): the contact
    force chatters from step to step while the panel binds (15-65 N here), so a fixed push
    count would sample it at a random phase of that chatter."""
    reset, step = jit_env
    # 10 mm pushes: cross the staging gap, then a few more bind the yawed panel in the jamb
    gap_pushes = round(installer.env.cfg.scene.staging_gap / 0.01)
    states = []
    for yaw in (5.0, -5.0):
        state = reset(jax.random.key(0), InitialCondition.make(rot_offset_deg=(0, 0, yaw)))
        for i in range(gap_pushes + 12):
            state = step(state, STRAIGHT)
            force = installer.observe(state).surface_force
            if (
                i > gap_pushes
                and float(force[perception.LEFT] + force[perception.RIGHT])
                > installer.cfg.wedge_force
            ):
                break
        else:
            pytest.fail(f"yaw {yaw} deg: the panel never loaded its jambs")
        states.append(state)
    return states


def test_wedged_states_are_wedged(installer, wedged):
    geom = installer.geom
    # the wedge's geometry and load as the cues see them, at any approach speed and from the
    # hazard's 40 N (the default installer's alarms wait for a panel driven in, or 100 N)
    cfg = dataclasses.replace(
        installer.cfg, approach_speed=0.0, wedge_alarm_force=installer.cfg.wedge_force
    )
    for state in wedged:
        c = installer.observe(state)
        assert 0.0 < float(c.depth(geom)) < geom.full_depth - 0.01  # mid-depth
        assert bool(P.asymmetric_wedge(cfg, geom, c))
        assert bool(P.clearance_loss(cfg, geom, c))
        assert abs(float(jnp.rad2deg(c.rot_err[2]))) > 5.0  # yawed further while wedging


def _stalled_memory(installer, state):
    """Expert memory of a push that has made no progress for `expert_stall_steps`."""
    c = installer.observe(state)
    mem = E.init_memory(installer.cfg, installer.geom, c, jax.random.key(0))
    return mem.replace(
        phase=jnp.int32(E.INSERT),
        best_depth=c.depth(installer.geom),
        since_progress=jnp.int32(installer.cfg.expert_stall_steps),
    )


def test_recoveries_are_multimodal(installer, wedged):
    """At each wedged state, over 256 keys, the expert pivots left and right, each >= 30%, and
    the two modes are distinct actions (not one averaged push)."""
    cfg, geom = installer.cfg, installer.geom
    keys = jax.random.split(jax.random.key(7), 256)
    policy = jax.jit(jax.vmap(lambda c, k, m: E.expert_policy(cfg, geom, c, k, m), (None, 0, None)))
    for state in wedged:
        c = installer.observe(state)
        _, mem = policy(c, keys, _stalled_memory(installer, state))
        assert (np.asarray(mem.phase) == E.RETRACT).all()
        left = np.asarray(mem.pivot_dir) > 0
        assert 0.3 <= left.mean() <= 0.7
        assert (np.asarray(mem.pivot_axis) == 2).all()  # a yaw wedge pivots in yaw
        # the first pivot action of each sample, from the same wedged state
        pivoting = jax.tree.map(lambda x: x, mem).replace(
            phase=jnp.full((256,), E.PIVOT, jnp.int32), phase_steps=jnp.zeros(256, jnp.int32)
        )
        actions, _ = jax.jit(
            jax.vmap(lambda c, k, m: E.expert_policy(cfg, geom, c, k, m), (None, 0, 0))
        )(c, keys, pivoting)
        yaw = np.asarray(actions[:, 5])
        # each sample turns towards its own side's pivot target (pivot_deg off square): two
        # distinct actions, not one averaged push
        side = np.where(left, 1.0, -1.0)
        target = side * np.deg2rad(cfg.pivot_deg)
        expect = np.clip(-cfg.align_gain * (float(c.rot_err[2]) - target) / DEG5, -1.0, 1.0)
        np.testing.assert_allclose(yaw, expect, atol=1e-5)
        assert yaw[left].mean() - yaw[~left].mean() > 0.1


def test_both_pivot_sides_work(installer, act, jit_env, wedged):
    """From the wedged state, backing out and pivoting left or right swings the panel to
    different sides, and either way the expert then seats it."""
    _, step = jit_env
    c = installer.observe(wedged[0])
    pivot_yaw = {}
    for side in (1.0, -1.0):
        state = wedged[0]
        mem = E.force_recovery(
            installer.cfg, installer.geom, c, jax.random.key(0), _stalled_memory(installer, state)
        ).replace(pivot_dir=jnp.float32(side))
        for t in range(80):
            action, mem = act(state, jax.random.key(t), mem)
            if int(mem.phase) == E.WIGGLE and side not in pivot_yaw:
                pivot_yaw[side] = float(jnp.rad2deg(installer.observe(state).rot_err[2]))
            state = step(state, action)
            if float(state.done):
                break
        assert float(state.info["success"]) == 1.0, f"pivot {side:+.0f} did not seat"
    # the wedge was at ~+6 deg; the left pivot holds it left of square, the right one swings it
    # back past the left one by most of 2 x pivot_deg
    assert pivot_yaw[1.0] > 0.5
    assert pivot_yaw[1.0] - pivot_yaw[-1.0] > installer.cfg.pivot_deg


def test_slow_steady_progress_in_contact_is_not_a_stall(installer):
    """A push gaining 0.4 mm per step under 50 N gains 0.5 mm every two steps: progress, not a
    stall (the reference depth moves only when progress is counted). One that gains nothing is
    backed off after `expert_stall_steps`."""
    geom, cfg = installer.geom, installer.cfg
    decide = jax.jit(lambda c, k, m: E.expert_policy(cfg, geom, c, k, m))

    def cues(depth):
        return perception.Cues(
            tcp_pos=jnp.zeros(3), suction=jnp.ones(()),
            pos_err=jnp.array([depth - geom.full_depth, 0.0, 0.0]), rot_err=jnp.zeros(3),
            lin_vel=jnp.zeros(3), ang_vel=jnp.zeros(3), slip=jnp.zeros(3), slip_rot=jnp.zeros(3),
            surface_force=jnp.array([25.0, 25.0, 0.0, 0.0, 0.0]),
        )  # fmt: skip

    for gain, stalls in ((4e-4, False), (0.0, True)):
        depth = 0.02  # 20 mm in: entered, short of the seat zone
        mem = E.init_memory(cfg, geom, cues(depth), jax.random.key(0))
        mem = mem.replace(phase=jnp.int32(E.INSERT))
        phases = []
        for t in range(3 * cfg.expert_stall_steps):
            depth += gain
            _, mem = decide(cues(depth), jax.random.key(t), mem)
            phases.append(int(mem.phase))
        assert (E.RETRACT in phases) == stalls, [E.PHASES[p] for p in phases]


def test_aim_errors_are_drawn_within_bounds(installer):
    cfg = dataclasses.replace(installer.cfg, **HUMAN_AIM)
    c = perception.cues_from_privileged(jnp.zeros(41))
    mems = jax.vmap(lambda k: E.init_memory(cfg, installer.geom, c, k))(
        jax.random.split(jax.random.key(0), 512)
    )
    aim_pos, aim_rot = np.asarray(mems.aim_pos), np.rad2deg(np.asarray(mems.aim_rot))
    assert (aim_pos[:, 0] == 0).all()  # no aim error along the insertion axis
    assert np.abs(aim_pos[:, 1:]).max() <= HUMAN_AIM["aim_lateral"] + 1e-9
    assert np.abs(aim_rot[:, 0]).max() <= HUMAN_AIM["aim_roll_deg"] + 1e-6
    assert np.abs(aim_rot[:, 1:]).max() <= HUMAN_AIM["aim_tilt_deg"] + 1e-6
    assert aim_rot[:, 2].std() > 1.0  # actually spread
    perfect = E.init_memory(installer.cfg, installer.geom, c, jax.random.key(0))
    assert float(jnp.abs(perfect.aim_rot).max()) == 0.0


def test_expert_rollout_on_a_kinematic_batch(installer):
    """The scanned demo rollout and the while-loop evaluation: one trace each, finite records,
    memory re-initialised at every auto-reset."""
    fake = KinematicBatchEnv(installer.geom, 3, lateral=(0.002, -0.001), rot_deg=(1, 2, -3))
    roll = jax.jit(chex.assert_max_traces(lambda c: expert_rollout(installer, fake, c, 40), n=1))
    carry = init_carry(installer, fake, jax.random.key(0))
    carry, rec = roll(carry)
    carry, _ = roll(carry)  # second round: same program, no retrace
    chex.assert_tree_all_finite(rec)
    chex.assert_shape(rec["actions"], (40, 3, 7))
    done = np.asarray(rec["done"])
    assert done.sum() >= 3 and np.asarray(rec["success"])[done].all()
    # right after an episode ends, the expert starts aligning afresh
    t, e = np.argwhere(done[:-1])[0]
    assert int(rec["phase"][t + 1, e]) == E.ALIGN
    stats = jax.jit(lambda k: evaluate_expert(installer, fake, k))(jax.random.key(1))
    assert np.asarray(stats["success"]).all() and np.asarray(stats["finished"]).all()
    assert (np.asarray(stats["steps"]) < 40).all()


def test_a_demo_rollout_stops_once_each_world_has_given_its_episodes(installer):
    """Stage I's loop (`episodes` per world) records what the whole scan records up to the
    step where the last world ends its last episode, zeros after, and the demo set dealt from
    it is the scan's."""
    fake = KinematicBatchEnv(installer.geom, 3, lateral=(0.002, -0.001), rot_deg=(1, 2, -3))
    carry = init_carry(installer, fake, jax.random.key(0))
    episodes = jnp.array([2, 1, 1])  # 4 demonstrations from 3 worlds, dealt round-robin
    _, whole = jax.jit(lambda c: expert_rollout(installer, fake, c, 80))(carry)
    _, cut = jax.jit(lambda c: expert_rollout(installer, fake, c, 80, episodes))(carry)
    ended = np.cumsum(np.asarray(whole["terminated"] | whole["truncated"]), axis=0)
    stop = int(np.argmax((ended >= np.asarray(episodes)).all(axis=1))) + 1
    assert 0 < stop < 80
    jax.tree.map(lambda c, w: np.testing.assert_array_equal(c[:stop], w[:stop]), cut, whole)
    assert not any(np.asarray(c[stop:]).any() for c in jax.tree.leaves(cut))
    keys = ("observations", "actions", "rewards", "terminated", "truncated", "next_observations")
    demos = [
        replay.from_episodes(
            replay.transition(**{k: r[k] for k in keys}, intervened=jnp.zeros_like(r["done"])), 4
        )[0]
        for r in (whole, cut)
    ]
    size = int(demos[0].size)
    assert 0 < size == int(demos[1].size) <= 3 * stop
    same = lambda a, b: np.testing.assert_array_equal(a[:size], b[:size])
    jax.tree.map(same, demos[0].data, demos[1].data)
    jax.tree.map(np.testing.assert_array_equal, demos[0].final_obs, demos[1].final_obs)


@pytest.mark.slow
def test_human_aim_expert_on_random_starts(env):
    """The demonstrating expert on 6 random starts of the full randomisation: all seat within
    the horizon and it pivots to both sides."""
    installer = E.Installer.make(env, InstallerConfig(**HUMAN_AIM))
    stats = jax.jit(lambda k: evaluate_expert(installer, BatchEnv(env, 6), k))(jax.random.key(3))
    assert np.asarray(stats["success"]).all()
    assert int(np.asarray(stats["pivots_left"]).sum()) >= 1
    assert int(np.asarray(stats["pivots_right"]).sum()) >= 1
