"""Control sharing: takeover, hand-back, stored actions, metrics, chunk re-planning.

The logic is tested on a kinematic stand-in for the batch env (a panel that follows the action
and binds at the opening when it does not fit), which compiles in seconds; one (slow) test runs
the real MJX batch env for jit hygiene and finiteness."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax.envs.window_insertion import PROPRIO_DIM, STATE_DIM, State
from iil_jax.installer import perception
from iil_jax.installer import predicates as P
from iil_jax.installer.expert import Installer
from iil_jax.installer.sharing import ChunkQueue, ControlSharing, next_chunk_action

PUSH = np.array([1.0, 0, 0, 0, 0, 0, 1.0], np.float32)  # straight in at full speed, suction on
DEG5 = np.deg2rad(5.0)


class KinematicBatchEnv:
    """`num_envs` kinematic panels with the BatchEnv interface (reset/step, auto-reset).

    The panel centre and orientation move by exactly the commanded deltas. A corner that
    overhangs the opening cannot pass the buck face: the panel binds there with 150 N on the left
    jamb. The stop holds it at full depth. Success: seated, slow and centred."""

    def __init__(
        self, geom: perception.Geometry, num_envs: int, lateral=(0.0, 0.0), rot_deg=(0, 0, 0)
    ):
        self.geom = geom
        self.num_envs = num_envs
        self.start_pos = jnp.array([-0.09, *lateral], jnp.float32)
        self.start_rot = jnp.deg2rad(jnp.asarray(rot_deg, jnp.float32))
        self.horizon = 80

    def _obs(self, pos, rot, vel, force):
        seat = jnp.asarray(self.geom.seat_pos, jnp.float32)
        proprio = jnp.zeros(PROPRIO_DIM).at[14:17].set(seat + pos).at[17].set(1.0)
        state = jnp.concatenate(
            [proprio, pos * 100.0, rot / DEG5, vel, jnp.zeros(9), jnp.log1p(force / 10.0)]
        )
        return {"proprio": proprio, "privileged": state.astype(jnp.float32)}

    def _world(self, pos, rot, vel, force, step, reward, flags):
        depth = self.geom.full_depth + pos[0]
        f32 = lambda b: jnp.asarray(b, jnp.float32)
        obs = self._obs(pos, rot, vel, force)
        return State(
            data={"pos": pos, "rot": rot},
            obs=obs,
            reward=f32(reward),
            done=f32(flags["terminated"] | flags["truncated"]),
            metrics={
                "env/insertion_depth": depth,
                "env/max_contact_force": jnp.max(force),
                "env/angular_error_deg": jnp.rad2deg(jnp.linalg.norm(rot)),
                "env/suction_on": f32(1.0),
            },
            info={
                "step": step,
                **{k: f32(v) for k, v in flags.items()},
                "terminal_obs": obs,
                "privileged": obs["privileged"],  # what the installer reads, as the real env's
            },
        )

    def _reset_one(self):
        flags = {"terminated": False, "truncated": False, "success": False, "diverged": False}
        zero = jnp.zeros(3)
        return self._world(
            self.start_pos, self.start_rot, zero, jnp.zeros(5), jnp.int32(0), 0.0, flags
        )

    def reset(self, key):
        del key
        return jax.vmap(lambda _: self._reset_one())(jnp.arange(self.num_envs))

    def _step_one(self, s: State, a: jax.Array) -> State:
        g = self.geom
        a = jnp.clip(a, -1.0, 1.0)
        pos, rot = s.data["pos"], s.data["rot"]
        new_rot = rot + a[3:6] * DEG5
        new_pos = pos + a[:3] * g.max_delta_pos
        corners = perception.panel_corners(g, new_pos, new_rot)
        overhang = jnp.max(jnp.abs(corners[:, 1:]), axis=1) - g.opening_half
        corner_depth = corners[:, 0] + g.half_thickness
        bound = jnp.any((overhang > 0.0) & (corner_depth > 0.0)) & (new_pos[0] > pos[0])
        # bound: the overhanging corner stops at the face (the panel advances no further)
        stop_x = new_pos[0] - jnp.max(jnp.where(overhang > 0.0, corner_depth, -jnp.inf))
        new_x = jnp.where(bound, jnp.maximum(pos[0], jnp.minimum(new_pos[0], stop_x)), new_pos[0])
        new_pos = new_pos.at[0].set(jnp.minimum(new_x, 0.0))  # the stop
        vel = (new_pos - pos) / g.control_dt
        force = jnp.zeros(5).at[0].set(jnp.where(bound, 150.0, 0.0))
        seated = new_pos[0] > -1e-4
        success = seated & (jnp.linalg.norm(vel) < 0.01) & (jnp.linalg.norm(new_pos[1:]) < 0.002)
        step = s.info["step"] + 1
        flags = {
            "terminated": success,
            "truncated": ~success & (step >= self.horizon),
            "success": success,
            "diverged": False,
        }
        nxt = self._world(new_pos, new_rot, vel, force, step, success, flags)
        fresh = self._reset_one()
        keep = ("terminated", "truncated", "success", "diverged", "terminal_obs")
        fresh = fresh.replace(
            reward=nxt.reward,
            done=nxt.done,
            metrics=nxt.metrics,
            info={**fresh.info, **{k: nxt.info[k] for k in keep}},
        )
        return jax.tree.map(lambda x, y: jnp.where(nxt.done > 0, x, y), fresh, nxt)

    def step(self, state, action):
        return jax.vmap(self._step_one)(state, action)


@pytest.fixture(scope="module")
def installer(env):
    return Installer.make(env)


def run_fake(installer, agent, steps, enabled=None, num_envs=1, **start):
    """Scans `steps` shared steps over the kinematic env with a fixed agent action (7,)."""
    fake = KinematicBatchEnv(installer.geom, num_envs, **start)
    sharing = ControlSharing(installer, fake)

    def go(key):
        ss = sharing.reset(key, enabled)

        def body(ss, _):
            drives = ss.installer_drives
            ss, out = sharing.step(ss, jnp.broadcast_to(jnp.asarray(agent), (num_envs, 7)))
            return ss, {**out, "drives": drives}

        return jax.lax.scan(body, ss, None, length=steps)

    _, out = jax.jit(go)(jax.random.key(0))
    return jax.device_get(out)


def test_takeover_before_entry_hands_back_squared_up(installer):
    """The agent pushes a panel 3 mm off centre: its edge would hit the jamb lip."""
    out = run_fake(installer, PUSH, 40, lateral=(0.003, 0.0))
    interv = out["transition"]["intervened"][:, 0]
    m = out["metrics"]
    np.testing.assert_array_equal(interv, out["drives"][:, 0])
    start = int(np.argmax(interv))
    assert start >= 1 and not interv[:start].any()
    assert m["installer/trigger/clearance_loss"][start, 0] == 1.0
    done = out["done"][:, 0]
    end = int(np.argmax(done))  # the first episode's last step
    assert done.any() and m["installer/takeover_start"][: end + 1, 0].sum() == 1.0
    back = start + int(np.argmin(interv[start:]))  # first agent step after the segment
    seg = back - start
    assert seg >= installer.cfg.min_takeover_steps and interv[start:back].all()
    # stored actions: the installer's while it drives (not the agent's push), the agent's after
    actions = out["transition"]["actions"][:, 0]
    assert not np.allclose(actions[start:back], PUSH)
    np.testing.assert_allclose(actions[back], PUSH)
    # handed back before the opening, squared up
    np.testing.assert_array_less(
        out["transition"]["observations"]["privileged"][back, 0, 18], -6.0 + 0.5
    )
    # the agent is told to re-plan when control comes back, not before
    replan = out["agent_must_replan"][:, 0]
    assert replan[back - 1] and not replan[: back - 1].any()
    # the squared-up panel then slides in under the agent's push and seats
    assert out["transition"]["rewards"][end, 0] == 1.0 and replan[end]
    assert not interv[back : end + 1].any()
    np.testing.assert_allclose(m["installer/episode/takeover_s"][end, 0], seg * 0.1, atol=1e-6)
    np.testing.assert_allclose(
        m["installer/episode/intervention_rate"][end, 0], seg / (end + 1), atol=1e-6
    )
    assert m["installer/episode/takeovers"][end, 0] == 1.0
    chex.assert_tree_all_finite(out)


def test_takeover_inside_hands_back_once_the_recovery_is_done(installer):
    """A 5 deg yawed panel pushed straight enters, then cannot go on (clearance loss inside,
    then it binds): the installer backs out, pivots and wiggles it square, and hands back as
    soon as the cue has cleared and the recovery is over; the agent's push then seats it."""
    out = run_fake(installer, PUSH, 60, rot_deg=(0, 0, 5))
    interv = out["transition"]["intervened"][:, 0]
    start = int(np.argmax(interv))
    assert start >= 1
    depth_at_start = out["transition"]["observations"]["privileged"][start, 0, 18] / 100.0 + 0.06
    assert depth_at_start > 0.0
    assert out["metrics"]["installer/trigger/clearance_loss"][start, 0] == 1.0
    done = out["done"][:, 0]
    end = int(np.argmax(done))
    assert done.any() and out["transition"]["rewards"][end, 0] == 1.0
    back = start + int(np.argmin(interv[start:]))  # first agent step after the segment
    assert start < back <= end, "the installer carried the insertion to the seat"
    assert back - start >= installer.cfg.min_takeover_steps
    assert not interv[back : end + 1].any()  # the agent finished the insertion itself
    # handed back square: the cue has cleared
    fired = [out["metrics"][f"installer/fired/{k}"][back, 0] for k in P.PREDICATES]
    assert not any(fired)
    np.testing.assert_allclose(out["transition"]["actions"][back, 0], PUSH)
    assert out["agent_must_replan"][back - 1, 0] and out["agent_must_replan"][end, 0]


def test_an_idle_stall_is_handed_back_once_corrected(installer):
    """An agent that hovers before the buck sets off the idle stall; the installer squares the
    panel up and hands back after its shortest segment instead of waiting for new depth."""
    hover = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)
    # a 3 s idle window keeps the scan short (the default waits 10 s)
    installer = Installer.make(installer.env, dataclasses.replace(installer.cfg, idle_window=30))
    out = run_fake(installer, hover, 70)
    interv = out["transition"]["intervened"][:, 0]
    start = int(np.argmax(interv))
    assert start >= installer.cfg.idle_window
    assert out["metrics"]["installer/trigger/stall"][start, 0] == 1.0
    back = start + int(np.argmin(interv[start:]))
    assert back > start and back - start <= installer.cfg.min_takeover_steps + 5
    assert not interv[back : back + installer.cfg.idle_window - 5].any()  # the clock restarted


def test_disabled_worlds_only_watch(installer):
    out = run_fake(installer, PUSH, 40, enabled=jnp.array([False]), rot_deg=(0, 0, 5))
    assert not out["transition"]["intervened"].any()
    assert not out["metrics"]["installer/takeover_start"].any()
    fired = lambda name: out["metrics"][f"installer/fired/{name}"][:, 0]
    # unwatched, the yawed panel enters, binds mid-depth, and stays bound
    assert fired("clearance_loss").any()
    assert fired("asymmetric_wedge").any()
    assert fired("stall").any()
    assert int(np.argmax(fired("stall"))) > int(np.argmax(fired("asymmetric_wedge")))


def test_a_square_push_is_never_interrupted(installer):
    out = run_fake(installer, PUSH, 8)
    assert not out["transition"]["intervened"].any()
    for name in P.PREDICATES:
        assert not out["metrics"][f"installer/fired/{name}"].any(), name
    assert out["transition"]["rewards"].sum() == 1.0


def test_interrupted_chunks_are_dropped(installer):
    """A chunked agent re-plans when its chunk runs out and whenever control comes back."""
    h, n, steps = 16, 2, 40  # chunks longer than a takeover: hand-back interrupts one
    fake = KinematicBatchEnv(installer.geom, n, lateral=(0.003, 0.0))
    sharing = ControlSharing(installer, fake)

    def go(key):
        ss = sharing.reset(key)
        queue = ChunkQueue.empty(n, h)

        def body(carry, _):
            ss, queue = carry
            plan = jnp.broadcast_to(jnp.asarray(PUSH), (n, h, 7))
            action, queue, replanned = next_chunk_action(queue, plan, ss.agent_must_replan)
            drives = ss.installer_drives
            ss, out = sharing.step(ss, action)
            return (ss, queue), {"replanned": replanned, "drives": drives, "done": out["done"]}

        return jax.lax.scan(body, (ss, queue), None, length=steps)[1]

    out = jax.device_get(jax.jit(go)(jax.random.key(1)))
    for e in range(n):
        replanned, drives, done = out["replanned"][:, e], out["drives"][:, e], out["done"][:, e]
        expect, used, since = [], [], h
        for t in range(steps):
            must = t == 0 or (not drives[t] and (drives[t - 1] or done[t - 1]))
            plan = must or since >= h
            expect.append(plan)
            used.append(since)
            since = 1 if plan else since + 1
        np.testing.assert_array_equal(replanned, expect)
        back = np.flatnonzero(drives[:-1] & ~drives[1:]) + 1
        assert len(back) >= 1 and replanned[back].all()
        # control came back with the old chunk not used up: it was dropped, not finished
        assert all(used[t] < h for t in back)


def test_next_chunk_action_pure():
    q = ChunkQueue.empty(2, 3)
    chunk = jnp.arange(2 * 3 * 7, dtype=jnp.float32).reshape(2, 3, 7)
    a, q, rep = next_chunk_action(q, chunk, jnp.array([False, False]))
    np.testing.assert_array_equal(rep, [True, True])  # an empty queue plans
    np.testing.assert_array_equal(a, chunk[:, 0])
    a, q, rep = next_chunk_action(q, chunk + 100, jnp.array([False, True]))
    np.testing.assert_array_equal(rep, [False, True])
    np.testing.assert_array_equal(a[0], chunk[0, 1])  # continues its chunk
    np.testing.assert_array_equal(a[1], chunk[1, 0] + 100)  # interrupted: new chunk, from 0
    np.testing.assert_array_equal(q.index, [2, 1])


@pytest.mark.slow  # ~3 min on a 2-core CPU: compiles the batched MJX step with the wrapper
def test_real_env_sharing_jits_once_and_stays_finite(batch_env, installer):
    sharing = ControlSharing(installer, batch_env)
    steps = 6

    def go(key):
        ss = sharing.reset(key)

        def body(c, k):
            ss = c
            a = jax.random.uniform(k, (2, 7), minval=-1.0, maxval=1.0).at[:, 6].set(1.0)
            ss, out = sharing.step(ss, a)
            return ss, {**out, "agent": a}

        return jax.lax.scan(body, ss, jax.random.split(key, steps))

    go = jax.jit(chex.assert_max_traces(go, n=1))
    ss, out = go(jax.random.key(3))
    ss2, _ = go(jax.random.key(4))  # a second key: same program, no retrace
    chex.assert_tree_all_finite((ss.env.obs, out["transition"], out["metrics"]))
    assert out["transition"]["intervened"].dtype == jnp.bool_
    interv = np.asarray(out["transition"]["intervened"])
    act, agent = np.asarray(out["transition"]["actions"]), np.asarray(out["agent"])
    np.testing.assert_allclose(act[~interv], agent[~interv])
    assert set(out["metrics"]) >= {f"installer/fired/{p}" for p in P.PREDICATES}
    assert set(out["metrics"]) >= {f"installer/hazard/{h}" for h in P.HAZARDS}
    chex.assert_shape(out["transition"]["observations"]["state"], (steps, 2, STATE_DIM))
    assert ss2.env.obs["state"].shape == (2, STATE_DIM)
