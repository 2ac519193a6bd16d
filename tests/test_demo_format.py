"""On-disk demos: round trip, cutting rollouts into episodes, replay layout, clear errors."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from iil_jax.data import demo_format as D
from iil_jax.envs import EnvConfig, WindowInsertionEnv
from iil_jax.installer import expert as E
from iil_jax.installer.rollouts import expert_rollout, init_carry
from tests.test_sharing import KinematicBatchEnv

SPEC = {"state": ((41,), np.float32), "proprio": ((18,), np.float32)}


def episode(length: int, seed: int, success: bool = True, modes=("state", "proprio")) -> D.Episode:
    rng = np.random.default_rng(seed)
    dims = {"state": 41, "proprio": 18}
    last = np.zeros(length, bool)
    last[-1] = True
    return D.Episode(
        obs={m: rng.normal(size=(length, dims[m])).astype(np.float32) for m in modes},
        final_obs={m: rng.normal(size=dims[m]).astype(np.float32) for m in modes},
        action=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
        reward=(last & success).astype(np.float32),
        terminated=last & success,
        truncated=last & ~success,
        intervened=rng.uniform(size=length) < 0.3,
        extras={"phase": rng.integers(0, 6, length).astype(np.int32)},
    )


@pytest.fixture
def saved(tmp_path):
    eps = [episode(5, 0), episode(3, 1), episode(7, 2, success=False)]
    path = D.save(tmp_path / "demos", eps, {"note": "test"})
    return path, eps


def test_round_trip(saved):
    path, eps = saved
    demos = D.load(path, SPEC)
    assert demos.num_episodes == 3 and demos.num_steps == 15
    np.testing.assert_array_equal(demos.episode_length, [5, 3, 7])
    np.testing.assert_array_equal(demos.episode_start, [0, 5, 8])
    for i, ep in enumerate(eps):
        back = demos.episode(i)
        for k in ("action", "reward", "terminated", "truncated", "intervened"):
            np.testing.assert_array_equal(getattr(back, k), getattr(ep, k))
        for m in ep.obs:
            np.testing.assert_array_equal(back.obs[m], ep.obs[m])
            np.testing.assert_array_equal(back.final_obs[m], ep.final_obs[m])
        np.testing.assert_array_equal(back.extras["phase"], ep.extras["phase"])
    meta = demos.metadata
    assert meta["format"] == D.FORMAT and meta["version"] == D.VERSION
    assert meta["note"] == "test" and meta["obs"]["state"] == {"shape": [41], "dtype": "float32"}


def test_transitions_for_the_replay_buffer(saved):
    path, eps = saved
    tr = D.load(path).to_transitions()
    assert tr["actions"].shape == (15, 1, 7) and tr["observations"]["state"].shape == (15, 1, 41)
    nxt = tr["next_observations"]["state"][:, 0]
    # inside an episode the successor is the next stored step; at its end, the final obs
    np.testing.assert_array_equal(nxt[0], eps[0].obs["state"][1])
    np.testing.assert_array_equal(nxt[4], eps[0].final_obs["state"])
    np.testing.assert_array_equal(nxt[7], eps[1].final_obs["state"])
    np.testing.assert_array_equal(nxt[14], eps[2].final_obs["state"])
    ends = tr["terminated"][:, 0] | tr["truncated"][:, 0]
    np.testing.assert_array_equal(np.flatnonzero(ends), [4, 7, 14])


def test_a_human_recorded_set_loads_the_same_way(tmp_path):
    """E.g. SpaceMouse teleoperation: proprio only, no expert annotations."""
    eps = [episode(4, s, modes=("proprio",)) for s in range(2)]
    eps = [dataclasses.replace(ep, extras={}) for ep in eps]  # no expert annotations
    path = D.save(tmp_path / "human", eps, {"operator": "A"}, source="human")
    demos = D.load(path, {"proprio": ((18,), np.float32)})
    assert demos.metadata["source"] == "human" and demos.num_episodes == 2
    assert demos.extras == {} and set(demos.obs) == {"proprio"}
    with pytest.raises(D.DemoFormatError, match="observation mode 'state'"):
        D.load(path, SPEC)  # a state-mode env needs its privileged observation too


def _rewrite(path, **arrays):
    """Replaces arrays in steps.npz (None deletes one)."""
    with np.load(path / D.STEPS_FILE) as z:
        data = {k: z[k] for k in z.files}
    for k, v in arrays.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(path / D.STEPS_FILE, **data)


def _meta(path, **changes):
    meta = json.loads((path / D.METADATA_FILE).read_text())
    meta.update(changes)
    (path / D.METADATA_FILE).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda p: _meta(p, version=99), "'version' is 99; this iil_jax reads version 1"),
        (lambda p: _meta(p, format="robomimic"), "'format' is 'robomimic'"),
        (lambda p: _meta(p, num_steps=16), "has shape \\(15, \\d+\\), expected \\(16, "),
        (lambda p: (p / D.METADATA_FILE).write_text("{oops"), "not valid JSON"),
        (lambda p: (p / D.METADATA_FILE).unlink(), "metadata.json: missing"),
        (lambda p: (p / D.STEPS_FILE).write_bytes(b"garbage"), "not a readable .npz"),
        (lambda p: _rewrite(p, action=None), "missing array 'action'"),
        (
            lambda p: _rewrite(p, action=np.zeros((15, 6), np.float32)),
            "'action' has shape \\(15, 6\\), expected \\(15, 7\\)",
        ),
        (
            lambda p: _rewrite(p, reward=np.zeros(15, np.float64)),
            "'reward' has dtype float64, expected float32",
        ),
        (
            lambda p: _rewrite(p, **{"obs/state": np.zeros((15, 40), np.float32)}),
            "'obs/state' has shape \\(15, 40\\)",
        ),
        (
            lambda p: _rewrite(p, **{"obs/state": np.full((15, 41), np.nan, np.float32)}),
            "'obs/state' contains NaN",
        ),
        (
            lambda p: _rewrite(p, action=np.full((15, 7), 2.0, np.float32)),
            "'action' leaves \\[-1, 1\\]",
        ),
        (
            lambda p: _rewrite(p, terminated=np.eye(1, 15, 2, dtype=bool)[0]),
            "'terminated' is set at step 2, which is not an episode's last",
        ),
        (
            lambda p: _rewrite(p, episode_length=np.array([5, 3, 6], np.int64)),
            "'episode_length' sums to 14, num_steps is 15",
        ),
        (
            lambda p: _rewrite(p, episode_start=np.array([0, 4, 8], np.int64)),
            "'episode_start' of episode 1 is 4, expected 5",
        ),
        (lambda p: _rewrite(p, extra_junk=np.zeros(3)), "unexpected arrays \\['extra_junk'\\]"),
        (lambda p: _rewrite(p, **{"extra/phase": None}), "missing array 'extra/phase'"),
    ],
)
def test_bad_files_are_rejected_with_a_clear_message(saved, break_it, message):
    path, _ = saved
    break_it(path)
    with pytest.raises(D.DemoFormatError, match=message):
        D.load(path)


def test_not_a_directory(tmp_path):
    with pytest.raises(D.DemoFormatError, match="not a demo directory"):
        D.load(tmp_path / "nowhere")
    with pytest.raises(D.DemoFormatError, match="no episodes"):
        D.save(tmp_path / "empty", [])


def test_episodes_from_rollout_keeps_complete_successes():
    """Two worlds, 6 steps: world 0 succeeds at t=2 and then runs on (unfinished); world 1 times
    out at t=1, then succeeds at t=5."""
    t_len, n = 6, 2
    done = np.zeros((t_len, n), bool)
    success = np.zeros((t_len, n), bool)
    done[2, 0] = success[2, 0] = True
    done[1, 1] = True
    done[5, 1] = success[5, 1] = True
    obs = np.arange(t_len * n, dtype=np.float32).reshape(t_len, n, 1) * np.ones(41, np.float32)
    rec = {
        "observations": {"state": obs},
        "next_observations": {"state": obs + 0.5},
        "actions": np.zeros((t_len, n, 7), np.float32),
        "rewards": success.astype(np.float32),
        "terminated": success,
        "truncated": done & ~success,
        "done": done,
        "success": success,
        "phase": np.ones((t_len, n), np.int32),
    }
    eps = D.episodes_from_rollout(rec, extras=("phase",))
    assert [len(e) for e in eps] == [3, 4]  # world 0's t=0..2, world 1's t=2..5
    np.testing.assert_array_equal(eps[0].obs["state"][:, 0], obs[0:3, 0, 0])
    np.testing.assert_array_equal(eps[1].obs["state"][:, 0], obs[2:6, 1, 0])
    np.testing.assert_array_equal(eps[1].final_obs["state"], obs[5, 1] + 0.5)
    assert eps[0].terminated[-1] and not eps[0].intervened.any()  # demonstrations
    both = D.episodes_from_rollout(rec, keep="all")
    assert [len(e) for e in both] == [2, 3, 4]  # ordered by the step they ended
    assert both[0].truncated[-1] and not both[0].terminated.any()


def test_a_scripted_rollout_saves_and_loads(env, tmp_path):
    """End to end on the kinematic stand-in: rollout -> successful episodes -> disk -> load."""
    installer = E.Installer.make(env)
    fake = KinematicBatchEnv(installer.geom, 2, lateral=(0.001, 0.0), rot_deg=(0, 1, 2))
    carry = init_carry(installer, fake, jax.random.key(0))
    _, rec = jax.jit(lambda c: expert_rollout(installer, fake, c, 50))(carry)
    eps = D.episodes_from_rollout(jax.device_get(rec), extras=("phase", "pivot_dir"))
    assert len(eps) >= 2
    path = D.save(tmp_path / "scripted", eps)
    # the stand-in observes the privileged vector, as the env's privileged mode does
    spec = WindowInsertionEnv(EnvConfig(obs_mode="privileged")).observation_spec()
    demos = D.load(path, spec)
    assert demos.num_episodes == len(eps)
    ends = demos.episode_start + demos.episode_length - 1
    assert (demos.reward[ends] == 1.0).all() and demos.terminated[ends].all()
    summary = D.summary(demos)
    assert summary["success_rate"] == 1.0 and summary["obs_modes"] == ["privileged", "proprio"]
    shutil.rmtree(path)


@pytest.mark.slow
def test_demos_cli(tmp_path):
    from iil_jax import demos as cli

    out = tmp_path / "cli"
    assert cli.main(["--num", "2", "--num-envs", "2", "--steps", "60", "--out", str(out)]) == 0
    demos = D.load(out)
    assert demos.num_episodes == 2 and demos.metadata["aim"] == "human"
    assert set(demos.extras) == {"phase", "pivot_dir"}
