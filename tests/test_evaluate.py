"""`python -m iil_jax.evaluate`: the report it writes, pinned starts, seed sweeps, exported
policies, the video's third-person view, and exit 2 with the reason for checkpoints it cannot use.

The checkpoints are built without training (nothing here judges a policy's quality): a freshly
created agent of the tiny test config, saved the way `training.loop.run` saves, as the agent of
a `TrainState` whose buffers and collector are small stand-ins (evaluation restores only the
agent). So the whole file compiles one MJX program, the evaluation loop, shared by every fast
test; the video and the comparison with the trainer's own evaluation compile more and are
marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax import checkpoint, evaluate, train, video
from iil_jax import config as config_lib
from iil_jax.agents import AGENTS
from iil_jax.envs import ACTION_DIM, scene, viewer
from iil_jax.installer import judge
from iil_jax.installer.predicates import HAZARDS
from iil_jax.training import evaluator, loop, phases

from . import _experiments
from .test_train import TINY

EPISODES = 2  # the tiny config's eval_episodes: the program the trainer compiles is the same size


def _zeros(abstract):
    """Concrete zeros shaped like an abstract tree (typed PRNG keys included)."""
    key_shape = jax.random.key_data(jax.random.key(0)).shape

    def leaf(s):
        if jax.dtypes.issubdtype(s.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(jnp.zeros((*s.shape, *key_shape), jnp.uint32))
        return jnp.zeros(s.shape, s.dtype)

    return jax.tree.map(leaf, abstract)


def _save_run(run_dir, cfg, seeds, meta_config=None):
    """A run directory holding checkpoint 0 of freshly created agents (one per seed)."""
    abstract_agent = checkpoint.abstract_policy(cfg, len(seeds))
    spec = phases.protocol(cfg).env.observation_spec()
    obs = {k: jnp.zeros((cfg.env.num_envs, *shape), dtype) for k, (shape, dtype) in spec.items()}
    agent_cls = AGENTS[cfg.method["agent"]]
    agents = [agent_cls.create(jax.random.key(s), obs, ACTION_DIM, cfg.agent) for s in seeds]
    agent = agents[0] if len(seeds) == 1 else jax.tree.map(lambda *x: jnp.stack(x), *agents)
    jax.tree.map(lambda a, b: np.testing.assert_equal(a.shape, b.shape), agent, abstract_agent)
    per_seed = lambda x: x if len(seeds) == 1 else jnp.stack([x] * len(seeds))
    state = phases.TrainState(
        agent=agent,
        offline={"rows": per_seed(jnp.zeros((3, 2)))},
        online=None,
        collector={"queue": per_seed(jnp.zeros(2, jnp.int32))},
        epoch=per_seed(jnp.zeros((), jnp.int32)),
        key=loop.seed_keys(tuple(seeds)),
    )
    meta = {
        "config": meta_config or config_lib.to_dict(cfg),
        "seeds": list(seeds),
        "env_steps": 0,
        "logger": {},
    }
    mngr = checkpoint.manager(run_dir / checkpoint.CHECKPOINT_DIR)
    checkpoint.save(mngr, 0, state, meta)
    return run_dir


@pytest.fixture(scope="module")
def tiny():
    """The tiny test config (builds nothing)."""
    return config_lib.load_config(train.DEFAULT_CONFIG, TINY)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny):
    """{'single': a one-seed run dir, 'sweep': a two-seed run dir, 'config': their config}."""
    cfg = tiny
    root = tmp_path_factory.mktemp("runs")
    return {
        "config": cfg,
        "single": _save_run(root / "single", cfg, (0,)),
        "sweep": _save_run(root / "sweep", cfg, (3, 4)),
    }


def _cli(*args):
    return evaluate.main([*map(str, args), "--episodes", str(EPISODES), "--no-compile-cache"])


def test_cli_writes_the_report_as_json(runs, tmp_path, capsys):
    t0 = time.perf_counter()
    out = tmp_path / "report.json"
    assert _cli(runs["single"], "--out", out) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["episodes"] == EPISODES and r["seeds"] == [0] and r["checkpoint_step"] == 0
    assert r["condition"] == {"randomised": list(evaluator.PIN_FIELDS)}
    assert r["machine"]["device"].startswith("cpu")  # the card the report was measured on
    (s,) = r["per_seed"]
    assert s["episodes"] == EPISODES
    assert s["successes"] + sum(s["failures"].values()) == EPISODES
    assert set(s["failures"]) == set(evaluator.FAILURE_MODES)
    assert 0.0 <= s["success_ci95"][0] <= s["success_rate"] <= s["success_ci95"][1] <= 1.0
    assert set(s["time_to_seat_s"]) == {"mean", "median"}
    assert set(s["hazards"]) == set(HAZARDS)
    for h in s["hazards"].values():
        assert 0 <= h["episodes"] <= EPISODES and h["steps"] >= h["episodes"]
    ep = s["per_episode"]
    assert len(ep["outcome"]) == len(ep["steps"]) == EPISODES
    assert all(1 <= n <= runs["config"].env.horizon for n in ep["steps"])
    for k in HAZARDS:
        assert sum(ep["hazard_steps"][k]) == s["hazards"][k]["steps"]
        assert all(0 <= n <= m for n, m in zip(ep["hazard_steps"][k], ep["steps"], strict=True))
    cfg = runs["config"].env
    assert np.all(np.abs(ep["start"]["pos_offset_mm"]) <= cfg.pos_noise * 1000 + 1e-3)
    assert np.all(np.abs(ep["start"]["rot_offset_deg"]) <= cfg.rot_noise_deg + 1e-3)
    assert "95% CI" in printed and "hazards:" in printed and "time to seat" in printed
    print(f"first evaluation (compiles the loop): {time.perf_counter() - t0:.0f} s")


def test_default_out_goes_into_the_run_dir(runs, capsys):
    before = set(runs["single"].glob("eval_*.json"))
    # a checkpoints/<epoch>/ source names its run dir and its step
    assert _cli(runs["single"] / "checkpoints" / "0") == 0
    (new,) = set(runs["single"].glob("eval_*.json")) - before
    assert json.loads(new.read_text())["checkpoint_step"] == 0
    assert str(new) in capsys.readouterr().out


def test_a_pinned_condition_pins_every_start(runs, tmp_path):
    out = tmp_path / "pinned.json"
    args = ("--pos-offset", "1,-2,0.5", "--rot-offset", "0,0,2", "--friction", "0.7")
    assert _cli(runs["single"], *args, "--out", out) == 0
    r = json.loads(out.read_text())
    assert r["condition"] == {
        "randomised": [],
        "pos_offset_mm": [1.0, -2.0, 0.5],
        "rot_offset_deg": [0.0, 0.0, 2.0],
        "friction": 0.7,
    }
    start = r["per_seed"][0]["per_episode"]["start"]
    np.testing.assert_allclose(start["pos_offset_mm"], [[1.0, -2.0, 0.5]] * EPISODES, atol=1e-3)
    np.testing.assert_allclose(start["rot_offset_deg"], [[0.0, 0.0, 2.0]] * EPISODES, atol=1e-3)
    np.testing.assert_allclose(start["friction"], 0.7, atol=1e-4)
    # pinning one part leaves the rest random: friction pinned, pose still drawn per episode
    assert _cli(runs["single"], "--friction", "0.5", "--out", out) == 0
    r = json.loads(out.read_text())
    start = r["per_seed"][0]["per_episode"]["start"]
    assert r["condition"]["randomised"] == ["pos_offset", "rot_offset_deg"]
    np.testing.assert_allclose(start["friction"], 0.5, atol=1e-4)
    assert start["pos_offset_mm"][0] != start["pos_offset_mm"][1]


def test_a_sweep_evaluates_every_seed_or_the_one_asked_for(runs, tmp_path):
    out = tmp_path / "sweep.json"
    assert _cli(runs["sweep"], "--out", out) == 0
    r = json.loads(out.read_text())
    assert r["seeds"] == [3, 4] and "success_rate_std" in r
    # every seed sees the same held-out starts
    a, b = (s["per_episode"]["start"] for s in r["per_seed"])
    assert a == b
    assert _cli(runs["sweep"], "--seed-index", "1", "--out", out) == 0
    one = json.loads(out.read_text())
    assert one["seeds"] == [4]
    # and it is seed 4's agent that acted: its episodes are the sweep's second seed's
    first, second = r["per_seed"]
    (chosen,) = one["per_seed"]
    depth = lambda s: s["final_depth_mm_mean"]  # continuous: where the episodes ended
    assert abs(depth(first) - depth(second)) > 1e-2  # the two seeds act differently
    assert depth(chosen) == pytest.approx(depth(second), abs=1e-3)
    assert chosen["per_episode"]["outcome"] == second["per_episode"]["outcome"]


def test_the_predicate_judge_flies_the_seed_of_a_sweep_it_is_told(runs):
    """experiments/eval_predicates.py's `run:RUN_DIR@K` pilot acts with seed K's agent; a
    sweep named without K, a K it does not hold, or a missing run, is refused with the reason."""
    from types import SimpleNamespace

    from iil_jax.envs import WindowInsertionEnv

    eval_predicates = _experiments.load("eval_predicates")
    cfg, sweep = runs["config"], runs["sweep"]
    env = WindowInsertionEnv(cfg.env)  # built, never stepped: the pilot reads its obs mode
    cases = (
        (f"run:{sweep}", "@K, K from 0 to 1"),
        (f"run:{sweep}@2", "holds 2"),
        (f"run:{sweep.parent / 'nowhere'}@0", "no checkpoints found"),
    )
    for name, reason in cases:
        with pytest.raises(SystemExit, match=reason):
            eval_predicates.make_pilot(name, env)
    spec = env.observation_spec()
    state = SimpleNamespace(obs={k: jnp.ones((2, *sh), dt) for k, (sh, dt) in spec.items()})
    key = jax.random.key(0)

    def first_action(pilot):
        return np.asarray(pilot.act(pilot.init(key, state), state, key)[0])

    _, agent, seeds, _ = evaluate.restore_source(sweep)
    horizon = cfg.agent.horizon
    own = [first_action(judge.agent_pilot(loop.seed_slice(agent, i, 2), horizon)) for i in (0, 1)]
    assert np.abs(own[0] - own[1]).max() > 1e-3  # the two seeds act differently
    pilot, desc = eval_predicates.make_pilot(f"run:{sweep}@1", env)
    assert desc["seed"] == seeds[1] == 4
    np.testing.assert_allclose(first_action(pilot), own[1], atol=1e-6)


def test_unusable_checkpoints_and_arguments_exit_2_with_the_reason(runs, tmp_path, capsys):
    cases = [
        ((tmp_path / "nowhere",), "no checkpoints found"),
        ((runs["single"], "--checkpoint-step", "7"), "no checkpoint 7"),
        ((runs["sweep"], "--seed-index", "2"), "--seed-index 2"),
        ((runs["single"], "--rot-offset", "0,0,30"), "leading corner"),
        ((runs["single"], "--pos-offset", "1,2"), "--pos-offset"),
    ]
    # a checkpoint written by another config: its agent's networks are narrower than the saved
    # config says
    other = config_lib.to_dict(runs["config"])
    other["agent"]["actor_hidden_dims"] = [64, 64]
    _save_run(tmp_path / "mismatched", runs["config"], (0,), meta_config=other)
    cases.append(((tmp_path / "mismatched",), "this config builds"))
    # a corrupt one: the metadata file is garbage
    corrupt = _save_run(tmp_path / "corrupt", runs["config"], (0,))
    for f in (corrupt / "checkpoints" / "0" / "meta").iterdir():
        f.write_text("{not json")
    cases.append(((corrupt,), "unreadable"))
    for args, message in cases:
        assert _cli(*args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err, (args, err)


def test_video_falls_back_to_gif_without_an_mp4_encoder(tmp_path, monkeypatch, capsys):
    from PIL import Image, ImageSequence

    frames = [Image.new("RGB", (33, 21), (i * 40, 0, 0)) for i in range(3)]
    monkeypatch.setattr(video.shutil, "which", lambda _: None)
    monkeypatch.setitem(sys.modules, "imageio", None)  # import fails
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    written = video.write_video(frames, tmp_path / "clip.mp4", 10, [1, 1, 4])
    assert written == tmp_path / "clip.gif" and written.is_file()
    assert "no MP4 encoder" in capsys.readouterr().err
    img = Image.open(written)
    assert img.n_frames == 3
    assert [f.info["duration"] for f in ImageSequence.Iterator(img)] == [100, 100, 400]


def _run_report(path):
    r = json.loads(path.read_text())
    for seed in r["per_seed"]:
        seed.pop("eval_s")
    return r


def test_an_export_directory_evaluates_as_its_run(runs, tmp_path, capsys):
    """An export's jax/ policy acts exactly as the checkpoint it came from: same episodes."""
    cfg, agent = checkpoint.restore_agent(runs["single"])
    export_dir = tmp_path / "export"
    info = {"run": "single", "epoch": 0, "env_steps": 0, "seed": 0}
    checkpoint.save_policy(export_dir / checkpoint.EXPORT_JAX_DIR, cfg, agent, info)
    ours, theirs = tmp_path / "policy.json", tmp_path / "run.json"
    assert _cli(runs["single"], "--out", theirs) == 0
    capsys.readouterr()
    assert _cli(export_dir, "--out", ours) == 0
    assert "exported policy" in capsys.readouterr().out
    policy, run = _run_report(ours), _run_report(theirs)
    assert policy["source_kind"] == "policy" and run["source_kind"] == "run"
    assert policy["per_seed"] == run["per_seed"] and policy["seeds"] == [0]
    # its jax/ directory is a source too, and the default report goes into the export directory
    assert _cli(export_dir / checkpoint.EXPORT_JAX_DIR) == 0
    assert [p.name for p in export_dir.glob("eval_*.json")]
    # one agent: no steps to choose, one seed
    assert _cli(export_dir, "--checkpoint-step", "3") == 2
    assert "holds one agent" in capsys.readouterr().err
    assert _cli(export_dir, "--seed-index", "1") == 2
    assert "--seed-index 1" in capsys.readouterr().err


@pytest.mark.skipif(
    jax.default_backend() != "cpu", reason="the fallback is for machines without GPU"
)
def test_a_warp_policy_is_evaluated_with_impl_jax_on_a_cpu(runs, tmp_path, capsys):
    cfg, agent = checkpoint.restore_agent(runs["single"])
    warp = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, impl="warp"))
    checkpoint.save_policy(tmp_path / "warp", warp, agent)
    out = tmp_path / "report.json"
    assert _cli(tmp_path / "warp", "--out", out) == 0
    err = capsys.readouterr().err
    assert len([line for line in err.splitlines() if "impl=jax" in line]) == 1
    r = json.loads(out.read_text())
    assert r["impl"] == "jax" and "impl=warp" in r["impl_note"]


# ---------------------------------------------------------------------------------- video
def _staging_qpos(mj_model, info):
    import mujoco

    qpos = np.array(mujoco.MjData(mj_model).qpos)
    qpos[info.arm_qpos_adr] = info.q_staging
    pa = info.panel_qpos_adr
    qpos[pa : pa + 3], qpos[pa + 3 : pa + 7] = info.staging_pos, info.seat_quat
    return qpos


def _fake_rollout(monkeypatch, cfg, frames=3):
    """`evaluate.video`'s rollout and ray caster replaced by stand-ins (nothing compiles): one
    episode of `frames` frames at the staging pose, policy cameras in flat colours."""
    mj_model, info = scene.build(cfg.env.scene)
    qpos = np.repeat(_staging_qpos(mj_model, info)[None, None], frames, 0)
    rec = {
        "qpos": qpos,
        "alive": np.ones((frames, 1), bool),
        "depth": np.linspace(0, 0.06, frames)[:, None],
        "force": np.zeros((frames, 1)),
        "success": np.array([True]),
    }
    monkeypatch.setattr(video, "make_video_rollout", lambda *a: lambda *b: rec)

    def drawer(cfg, size):
        return lambda q: {c: np.full((len(q), size, size, 3), v, np.uint8)
                          for c, v in (("wrist", 60), ("side", 120))}  # fmt: skip

    monkeypatch.setattr(video, "make_drawer", drawer)


def test_the_third_person_view_renders_the_workcell(tiny):
    cfg = tiny
    mj_model, info = scene.build(cfg.env.scene)
    try:
        view = viewer.ThirdPersonViewer(mj_model, *video.view_shape(64))
    except viewer.ViewerUnavailable as e:
        pytest.skip(f"no GL here: {e}")
    with view:
        img = view(_staging_qpos(mj_model, info))
    assert img.shape == (*video.view_shape(64), 3) and img.dtype == np.uint8
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 50 and img.std() > 10  # a scene, not one flat colour
    # the arm's orange links are in view
    orange = (img[..., 0] > 150) & (img[..., 1] < 140) & (img[..., 2] < 80)
    assert orange.mean() > 0.005


def test_the_video_shows_the_view_beside_the_cameras_or_falls_back(
    tiny, tmp_path, monkeypatch, capsys
):
    from PIL import Image

    cfg, size = tiny, 32
    _fake_rollout(monkeypatch, cfg)
    args = (cfg, None, None, evaluator.Condition(), 1, EPISODES)
    try:
        viewer.ThirdPersonViewer(scene.build(cfg.env.scene)[0], 8, 8).close()
        has_gl = True
    except viewer.ViewerUnavailable:
        has_gl = False
    if has_gl:
        v = video.video(*args, tmp_path / "view.gif", size)
        assert v["third_person"] and v["frames"] == 3
        view_h, view_w = video.view_shape(size)
        img = Image.open(tmp_path / "view.gif")
        assert img.size == (view_w + 4 + size, view_h + 18)
        frame = np.asarray(img.convert("RGB"))
        assert frame[:view_h, :view_w].std() > 10  # the rendered scene
        wrist = frame[:size, view_w + 4 :].astype(float)  # the stand-in's flat grey 60
        assert abs(wrist.mean() - 60) < 3 and wrist.std() < 3

    # no GL context: a one-line note, and the policy cameras alone
    def no_gl(*_):
        raise RuntimeError("gladLoadGL error\nmore detail")

    monkeypatch.setattr(viewer, "new_renderer", no_gl)
    capsys.readouterr()
    v = video.video(*args, tmp_path / "cams.gif", size)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without the third-person view" in err[0] and "libosmesa6" in err[0]
    assert not v["third_person"]
    assert Image.open(tmp_path / "cams.gif").size == (2 * size + 4, size + 18)


def test_a_video_stride_keeps_real_time_and_the_last_frame(tiny, tmp_path, monkeypatch):
    _fake_rollout(monkeypatch, tiny, frames=6)  # steps 0..5
    monkeypatch.setattr(viewer, "new_renderer", lambda *_: (_ for _ in ()).throw(RuntimeError()))
    args = (tiny, None, None, evaluator.Condition(), 1, EPISODES, tmp_path / "s.gif", 16)
    whole, strided = video.video(*args), video.video(*args, stride=2)
    assert whole["frames"] == 6 and strided["frames"] == 4  # steps 0, 2, 4 and the last, 5
    assert strided["duration_s"] == whole["duration_s"]  # each kept frame shown for 2 steps


@pytest.mark.slow  # compiles the video rollout and the ray caster (~3-6 min on 2 CPU cores)
def test_video_shows_each_episode_to_its_end(runs, tmp_path):
    from PIL import Image, ImageSequence

    out, gif = tmp_path / "report.json", tmp_path / "clip.gif"
    args = ("--video", gif, "--video-episodes", "2", "--video-size", "32", "--out", out)
    assert _cli(runs["single"], *args) == 0
    v = json.loads(out.read_text())["video"]
    assert v["path"] == str(gif) and len(v["episodes"]) == 2
    # every step of each episode and its first frame, the last one held a little longer
    assert v["frames"] == sum(e["steps"] + 1 for e in v["episodes"])
    dt = runs["config"].env.control_dt
    held = v["frames"] + 2 * (video.HOLD_LAST - 1)
    assert v["duration_s"] == pytest.approx(held * dt)
    img = Image.open(gif)
    if v["third_person"]:  # view | wrist over side, the caption bar at least 18 pixels
        view_h, view_w = video.view_shape(32)
        assert img.size == (view_w + 4 + 32, view_h + 18)
    else:
        assert img.size == (2 * 32 + 4, 32 + 18)
    # Pillow merges identical consecutive frames into one longer one: compare the total time
    total_ms = sum(f.info["duration"] for f in ImageSequence.Iterator(img))
    assert total_ms == pytest.approx(held * dt * 1000)


@pytest.mark.slow  # compiles the trainer's evaluation program as well (~2-5 min)
def test_unpinned_episodes_equal_the_trainers_held_out_evaluation(runs):
    cfg = runs["config"]
    _, agent = checkpoint.restore_agent(runs["single"])
    key = jax.random.key(cfg.train.eval_seed)
    theirs = jax.device_get(loop.compile_phases(cfg).evaluate(agent, key))
    ours = jax.device_get(
        evaluator.make_evaluate(cfg, EPISODES)(agent, key, *evaluator.Condition().arrays())
    )
    for k in ("success", "steps"):
        np.testing.assert_array_equal(ours[k], theirs[k])
    for k, v in theirs["metrics"].items():
        np.testing.assert_allclose(ours["metrics"][k], v, rtol=1e-5, atol=1e-6, err_msg=k)
