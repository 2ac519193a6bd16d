"""The training entry point: config validation, and a tiny end-to-end run of the protocol."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import logging
import math
import re
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iil_jax import checkpoint, train
from iil_jax import config as config_lib
from iil_jax.outputs import RunLogger
from iil_jax.training import evaluator, loop

TINY = [
    "train.num_demos=2",
    "train.bc_steps=30",
    "train.warmup_steps=14",  # 7 control steps of 2 worlds: a warm-up epoch cut short
    "train.online_steps=20",
    "train.steps_per_epoch=10",
    "train.updates_per_epoch=5",
    "train.buffer_capacity=400",
    "train.eval_episodes=2",
    "env.num_envs=2",
    "env.horizon=40",
    "agent.actor_hidden_dims=[32,32]",
    "agent.critic_hidden_dims=[32,32]",
    "agent.batch_size=16",
]


@pytest.mark.parametrize(
    "override, key",
    [
        ("env.num_envs=many", "env.num_envs"),
        ("agent.alpah=3", "agent.alpah"),
        ("train.method=ppo", "train.method"),
        ("env.impl=cuda", "env.impl"),
        ("installer.stall_window=-1", "installer.stall_window"),
        ("agent.horizon=0", "agent.horizon"),
        ("train.warmup_steps=-5", "train.warmup_steps"),
        ("train.final_eval_rounds=0", "train.final_eval_rounds"),
        ("nonsense=1", "nonsense"),
        ("train=5", "train"),
        ("agent=foo", "agent"),
        ("env.obs_mode=proprio", "env.obs_mode"),
        ("agent.encoder.dtype=float16", "agent.encoder.dtype"),
        ("agent.encoder.shared=true", "agent.encoder.shared"),  # state obs: nothing to share
    ],
)
def test_bad_configs_are_rejected_naming_the_key(override, key):
    with pytest.raises(config_lib.ConfigError, match=key.replace(".", r"\.")):
        config_lib.load_config(None, [override])


def test_every_method_config_loads():
    for method in config_lib.METHODS:
        cfg = config_lib.load_config(f"configs/{method}.yaml")
        assert cfg.train.method == method
    assert config_lib.load_config("configs/fql_h1.yaml").agent.horizon == 1
    cfg = config_lib.load_config(train.DEFAULT_CONFIG, ["agent.alpha=30", "env.num_envs=8"])
    assert cfg.agent.alpha == 30.0 and cfg.env.num_envs == 8


def test_empty_sections_keep_their_defaults_and_repeated_sets_add_up(tmp_path):
    path = tmp_path / "sparse.yaml"
    path.write_text("train:\n  # seed: 3\nagent:\nenv:\n  num_envs: 2\n")  # null sections
    cfg = config_lib.load_config(path, ["agent.encoder.dtype=bfloat16"])
    assert cfg.env.num_envs == 2 and cfg.train == config_lib.TrainConfig()
    assert cfg.agent.encoder.dtype == "bfloat16"
    args = train.parser().parse_args(["--set", "env.num_envs=8", "--set", "agent.alpha=30"])
    assert args.set == ["env.num_envs=8", "agent.alpha=30"]


def test_main_rejects_a_bad_config_before_compiling(capsys):
    assert train.main(["--set", "env.horizon=0", "--no-compile-cache"]) == 2
    assert "env.horizon" in capsys.readouterr().err


def test_bad_seeds_and_resumes_are_rejected(tmp_path, capsys):
    for seeds in ("0,0", "a,b", ""):
        with pytest.raises(config_lib.ConfigError, match="--seeds"):
            train.parse_seeds(seeds)
    assert train.parse_seeds("0-3") == (0, 1, 2, 3)
    warp_map = ["--seeds", "0,1", "--set", "env.impl=warp", "env.batch_mode=map"]
    assert train.main([*warp_map, "--no-compile-cache"]) == 2
    assert "env.batch_mode=vmap" in capsys.readouterr().err
    assert train.main(["--resume", str(tmp_path), "--no-compile-cache"]) == 2
    assert "no checkpoints found" in capsys.readouterr().err


@pytest.mark.slow  # ~2.5 min of tracing on 2 CPU cores; the vmapped-seeds run below covers it too
def test_a_seed_sweep_traces_every_phase_with_the_arguments_run_passes():
    """The vmapped phases of `--seeds` (traced, not compiled: the slow test below runs them)."""
    cfg = _tiny_config(None)
    ph = loop.compile_phases(cfg, 2)
    state, stats = jax.eval_shape(ph.init, loop.seed_keys((0, 1)))
    state, _ = jax.eval_shape(lambda s: ph.update(s, 2, "bc"), state)
    state, out = jax.eval_shape(
        lambda s, on: ph.collect(s, 3, on, jnp.asarray(2)), state, jnp.asarray(True)
    )
    state, _ = jax.eval_shape(lambda s: ph.update(s, 2, "critic"), state)
    result = jax.eval_shape(ph.evaluate, state.agent, jax.random.key(0))
    for leaves in (stats, out, result):
        assert all(x.shape[:1] == (2,) for x in jax.tree.leaves(leaves))  # one row per seed
    assert state.epoch.shape == (2,)  # the counters, keys and buffers are per seed too


def _rows(run_dir):
    """Logged rows without wall-clock fields (which legitimately differ run to run), nor the
    rows that hold nothing else (each session's compilation times)."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["stage"] != "compile"]
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


@contextlib.contextmanager
def compiled_programs():
    """Collects the names of the jitted functions XLA compiles inside the block."""
    names = []

    class Names(logging.Handler):
        def emit(self, record):
            found = re.match(r"Compiling jit\((\w+)\)", record.getMessage())
            if found:
                names.append(found.group(1))

    handler, log = Names(), logging.getLogger("jax._src.interpreters.pxla")
    log.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        log.removeHandler(handler)


def _stand_in(abstract):
    """Arrays of the shapes and dtypes of `abstract` (zeros; keys split from one)."""

    def one(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.split(jax.random.key(0), a.shape) if a.shape else jax.random.key(0)
        return jnp.zeros(a.shape, a.dtype)

    return jax.tree.map(one, abstract)


def test_programs_compiled_ahead_are_the_ones_the_run_calls():
    """`train.compile_workers`: the run's programs, traced, lowered and compiled side by side
    before Stage I, are those its calls then find in jit's cache (shapes, static arguments and weak
    types as the run passes them), so nothing compiles twice."""
    cfg = config_lib.load_config(None, [*TINY, "train.warmup_updates=critic", "train.seed=7"])
    ph = loop.compile_phases(cfg)
    lowered = dict(ph.lower(loop.seed_keys((7,))))
    names = ["demos", "init", "collect", "evaluate", "update_bc", "update_online"]
    assert list(lowered) == [*names, "update_critic"]  # the physics first: they compile longest
    updates = {k: lowered[k] for k in ("update_bc", "update_online", "update_critic")}
    seconds = loop.precompile(updates.items(), workers=2)
    assert set(seconds) == set(updates) | {"trace", "wall"}
    state = _stand_in(loop.abstract_state(cfg))
    with compiled_programs() as compiled:
        for n, mode in ((cfg.train.bc_steps, "bc"), (5, "online"), (5, "critic")):
            jax.block_until_ready(ph.update(state, n, mode))
    assert "update_placed" not in compiled, compiled
    with compiled_programs() as compiled:  # the check sees a compilation where there is one
        ph.update(state, 1, "bc")
    assert "update_placed" in compiled


def test_precompile_compiles_each_program_while_the_next_is_traced():
    """`precompile` starts a program's compilation as soon as `lowered` yields it, before it
    draws the next (tracing is Python on the calling thread; on a pixel run it was 50 s spent
    before any compilation began)."""
    started = threading.Event()

    class Recorded:
        def __init__(self, lowered):
            self.lowered = lowered

        def compile(self):
            started.set()
            return self.lowered.compile()

    def programs():
        yield "first", Recorded(jax.jit(lambda x: jnp.sin(x) @ x).lower(jnp.ones((8, 8))))
        # still "tracing" the second: the first must already be compiling
        assert started.wait(timeout=60.0), "the first program waited for the second's tracing"
        yield "second", Recorded(jax.jit(lambda x: x * 2.0).lower(jnp.ones(3)))

    seconds = loop.precompile(programs(), workers=2)
    assert set(seconds) == {"first", "second", "trace", "wall"}
    assert seconds["trace"] <= seconds["wall"]


def _assert_rows_equal(a, b, rtol=0.0, atol=0.0, learner_rtol=None):
    """Rows equal key by key; `learner_rtol`, if given, for the `actor/` and `critic/` keys."""
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys(), (ra["stage"], ra.keys() ^ rb.keys())
        for k in ra:
            if isinstance(ra[k], float):
                learner = k.startswith(("actor/", "critic/")) and learner_rtol is not None
                tol = learner_rtol if learner else rtol
                np.testing.assert_allclose(ra[k], rb[k], rtol=tol, atol=atol, err_msg=k)
            else:
                assert ra[k] == rb[k], (k, ra["stage"])


def assert_rows_finite(rows):
    """Every float of every metrics row is finite, except where there was nothing to measure
    (NaN): no episode ended in the epoch, or none seated."""
    for r in rows:
        no_ends = r.get("train/episodes") == 0
        for k, v in r.items():
            undefined = k in ("train/success_rate", "eval/time_to_seat_s") or (
                no_ends and k.startswith("installer/episode/")
            )
            if isinstance(v, float) and not undefined:
                assert math.isfinite(v), (k, r["stage"])


def _tiny_config(tmp_path, *extra):
    return config_lib.load_config(
        train.DEFAULT_CONFIG,
        [*TINY, "train.online_steps=40", "train.checkpoint_every=1", *extra],
    )


@pytest.mark.slow  # ~6 min on 2 CPU cores (compiles the phases once; six runs reuse them)
def test_a_killed_and_resumed_run_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    cfg = _tiny_config(tmp_path)  # 1 warm-up + 2 online epochs
    whole, killed, paused = tmp_path / "whole", tmp_path / "killed", tmp_path / "paused"
    for d in (whole, killed, paused):
        d.mkdir()
    logger = RunLogger(whole, quiet=True)
    final_whole = loop.run(cfg, logger)
    logger.close()

    save = checkpoint.save

    def save_then_die(mngr, epoch, *args, **kw):
        save(mngr, epoch, *args, **kw)
        if epoch == 2:  # killed right after the checkpoint of the first online epoch
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save", save_then_die)
    logger = RunLogger(killed, quiet=True)
    with pytest.raises(KeyboardInterrupt):
        loop.run(cfg, logger)
    logger.close()
    monkeypatch.undo()
    # the killed process also logged nothing past its checkpoint here; a real kill may have:
    # rows after the checkpoint are dropped on resume
    with (killed / "metrics.jsonl").open("a") as f:
        f.write(json.dumps({"step": 999, "stage": "online", "seed": 0}) + "\n")
    logger = RunLogger(killed, quiet=True, resume=True)
    final_resumed = loop.run(cfg, logger, resume=True)
    logger.close()
    assert final_resumed == [{**final_whole[0], "time/eval_s": final_resumed[0]["time/eval_s"]}]
    _assert_rows_equal(_rows(whole), _rows(killed))
    # the trained agents are bitwise equal too
    _, agent_whole = checkpoint.restore_agent(whole)
    _, agent_resumed = checkpoint.restore_agent(killed)
    for a, b in zip(
        jax.tree.leaves(agent_whole.params), jax.tree.leaves(agent_resumed.params), strict=True
    ):
        np.testing.assert_array_equal(a, b)

    # --walltime-min: the process checkpoints after its first epoch past the limit and returns
    # without a final evaluation; resuming it twice more finishes the same run
    for resume in (False, True):
        logger = RunLogger(paused, quiet=True, resume=resume)
        assert loop.run(cfg, logger, resume=resume, walltime_s=1e-9) is None
        logger.close()
    saved = [d.name for d in (paused / checkpoint.CHECKPOINT_DIR).iterdir()]
    assert max(int(n) for n in saved if n.isdigit()) == 2
    assert "final" not in {r["stage"] for r in _rows(paused)}
    logger = RunLogger(paused, quiet=True, resume=True)
    final_paused = loop.run(cfg, logger, resume=True)
    logger.close()
    assert final_paused == [{**final_whole[0], "time/eval_s": final_paused[0]["time/eval_s"]}]
    _assert_rows_equal(_rows(whole), _rows(paused))


@pytest.mark.slow  # ~8 min on 2 CPU cores: compiles the phases single and vmapped
def test_two_vmapped_seeds_equal_the_seeds_run_one_by_one(tmp_path):
    cfg = _tiny_config(tmp_path)
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    logger = RunLogger(sweep, quiet=True)
    with compiled_programs() as compiled:
        finals = loop.run(cfg, logger, seeds=(0, 1))
    logger.close()
    # compiled ahead (`train.compile_workers`), each once: the run's calls found them all
    phases = {"init_placed": 1, "collect_placed": 1, "update_placed": 2}  # bc, online
    assert {k: compiled.count(k) for k in phases} == phases, compiled
    swept = _rows(sweep)
    by_seed = [[r for r in swept if r["seed"] == seed] for seed in (0, 1)]
    # the seeds really differ, so the equalities below cannot hold by mixing them up
    flow = [rows[1]["actor/flow_loss"] for rows in by_seed]
    assert abs(flow[0] - flow[1]) > 0.01 * abs(flow[1])
    for seed, final in zip((0, 1), finals, strict=True):
        d = tmp_path / f"seed{seed}"
        d.mkdir()
        logger = RunLogger(d, quiet=True)
        (single,) = loop.run(cfg, logger, seeds=(seed,))
        logger.close()
        # vmapped XLA kernels (the agents' networks) may round differently from unbatched
        # ones, and contact-rich physics amplifies that a little over a short run. The
        # learner's metrics are batch statistics over 16 samples whose observations hold
        # contact forces and velocities, the most sensitive part: with the seeds' worlds
        # folded, one online epoch's critic/grad_norm was seen 2.6% apart (before the fold,
        # actor/q_mean 2.15%), while the env and training metrics compared before it matched
        # within 1e-3. The vmapped update itself, given the single runs' states, matched them
        # to 5e-7.
        _assert_rows_equal(by_seed[seed], _rows(d), rtol=1e-3, atol=1e-4, learner_rtol=5e-2)
        assert single["eval/success_rate"] == final["eval/success_rate"]


@pytest.mark.slow  # ~8 min on 2 CPU cores: Warp's kernels compile for the CPU
def test_a_warp_sweep_runs_every_phase_with_the_seeds_worlds_in_one_batch(tmp_path):
    """A sweep under impl=warp, Stage I to the final evaluation: the seeds' worlds are one Warp
    batch, and Warp's shared contact buffers leave the seed vmap unbatched, in one seed's size
    (batched, they once escaped it as tracers and Stage I failed)."""
    pytest.importorskip("warp")
    cfg = _tiny_config(tmp_path, "env.impl=warp", "env.batch_mode=vmap")
    logger = RunLogger(tmp_path, quiet=True)
    finals = loop.run(cfg, logger, seeds=(0, 1))
    logger.close()
    assert len(finals) == 2 and all(0.0 <= f["eval/success_rate"] <= 1.0 for f in finals)
    rows = _rows(tmp_path)
    assert {r["seed"] for r in rows if r["stage"] == "final"} == {0, 1}
    losses = [r["critic/loss"] for r in rows if "critic/loss" in r]
    assert len(losses) >= 4 and np.isfinite(losses).all()  # 2 online epochs of 2 seeds
    limits = [r["env/solver_iteration_limit"] for r in rows if r["stage"] == "online"]
    assert len(limits) >= 4 and all(0.0 <= v <= 1.0 for v in limits)  # logged per epoch
    # Warp's kernels were built beside the programs' compilation, before Stage I
    logged = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    built = [r["time/compile_warp_kernels_s"] for r in logged if r["stage"] == "compile"]
    assert len(built) == 2 and min(built) > 0  # one compile row per seed
    # shapes only: run, Stage I would still be computing at exit, where tearing down JAX's CPU
    # client under it can hang the interpreter
    state, _ = jax.eval_shape(loop.compile_phases(cfg, 2).init, loop.seed_keys((0, 1)))
    data = state.collector.share.env.data
    n = cfg.env.num_envs
    assert data.qpos.shape[:2] == (2, n)  # per world: seed-major
    assert data._impl.contact__dist.shape == (n * cfg.env.warp_contacts_per_world,)
    assert data._impl.nacon.shape == (1,)


def run_main(config: str, overrides: list[str], tmp_path) -> Path:
    """`python -m iil_jax.train --config CONFIG --set ...` into tmp_path; checks that it exits 0
    and writes every run output; returns the run directory."""
    code = train.main(
        ["--no-compile-cache", "--config", config, "--set", *overrides, f"train.run_dir={tmp_path}"]
    )
    assert code == 0
    (run_dir,) = list(tmp_path.iterdir())
    for name in ("config.yaml", "metrics.jsonl", "metrics.csv", "curves.png", "final_eval.json"):
        assert (run_dir / name).is_file(), name
    return run_dir


@pytest.mark.slow  # ~5 min per method on 2 CPU cores: each compiles its own MJX programs
@pytest.mark.parametrize("method", list(config_lib.METHODS))
def test_tiny_end_to_end_run_of_each_method_writes_every_output(tmp_path, method):
    """Each Table 2 method's own config file through its stages on a tiny size."""
    sizes = [o for o in TINY if not o.startswith("agent.")]
    if method == "bc":
        sizes += [f"agent.policy.{o[len('agent.') :]}" for o in TINY if o.startswith("agent.")]
    elif method == "hil_serl":  # SAC: one width for actor and critics, and no BC stage
        sizes = [o for o in sizes if o != "train.bc_steps=30"]
        sizes += ["agent.hidden_dims=[32,32]", "agent.batch_size=16"]
    else:
        sizes += [o for o in TINY if o.startswith("agent.")]
    tensorboard = importlib.util.find_spec("tensorboardX") is not None  # the tb extra
    sizes.append(f"train.tensorboard={str(tensorboard).lower()}")
    sizes.append("train.final_eval_rounds=2")
    run_dir = run_main(f"configs/{method}.yaml", sizes, tmp_path)
    assert checkpoint.read_meta(run_dir)["config"]["train"]["method"] == method
    assert any((run_dir / "tb" / "seed0").glob("events.out.tfevents.*")) == tensorboard
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    stages = {r["stage"] for r in rows}
    online = config_lib.METHODS[method]["online"]
    expected = {"demos", "after_bc", "warmup", "online", "final"} if online else {"demos", "final"}
    if method != "hil_serl":  # SAC has no BC stage
        expected.add("bc")
    assert expected <= stages
    assert_rows_finite(rows)
    final = json.loads((run_dir / "final_eval.json").read_text())
    assert 0.0 <= final["eval/success_rate"] <= 1.0
    # two rounds of the 2 held-out episodes, pooled; the rows during training hold one round
    assert final["eval/episodes"] == 4
    assert all(
        r["eval/episodes"] == 2 for r in rows if "eval/episodes" in r and r["stage"] != "final"
    )
    # the run names its card and software, so a figure read from its files can too
    assert final["machine"]["device"] == f"cpu {jax.devices()[0].device_kind}"
    assert final["machine"]["jax"] == jax.__version__
    assert final["machine"]["mujoco-mjx"] is not None
    assert (
        sum(final[f"eval/failure/{m}"] for m in evaluator.FAILURE_MODES)
        + round(final["eval/success_rate"] * final["eval/episodes"])
        == final["eval/episodes"]
    )
    if not online:
        return
    bc_steps = 0 if method == "hil_serl" else 30
    # Stage II takes no gradient step: the counter stays at the BC stage's; it lasts
    # warmup_steps env steps (14: 7 control steps of 2 worlds, not a whole epoch of 10)
    warm_rows = [r for r in rows if r["stage"] == "warmup"]
    assert [r["step"] for r in warm_rows] == [14]
    for r in warm_rows:
        assert r["train/gradient_steps"] == bc_steps
    online_rows = [r for r in rows if r["stage"] == "online"]
    # Stage III: ceil(20 env steps / (2 worlds x 10 steps)) = 1 epoch of 5 updates
    assert len(online_rows) == 1 and online_rows[-1]["train/gradient_steps"] == bc_steps + 5
    assert any(k.startswith("critic/") for k in online_rows[-1])
    assert any(k.startswith("installer/") for k in online_rows[-1])
    if config_lib.METHODS[method]["interventions"] is False:
        assert all(r["installer/intervention_rate"] == 0 for r in online_rows)


def test_stage_two_lasts_warmup_steps_rounded_to_whole_control_steps():
    def of(num_envs, warmup_steps, steps_per_epoch=20):
        cfg = config_lib.load_config(
            None,
            [f"env.num_envs={num_envs}", f"train.warmup_steps={warmup_steps}",
             f"train.steps_per_epoch={steps_per_epoch}", "train.online_steps=1"],
        )  # fmt: skip
        warm, online = loop.epochs_of(cfg)
        return [loop.epoch_control_steps(cfg, e) for e in range(1, warm + online + 1)]

    # 2,000 env steps at 1,024 worlds: 2 control steps (2,048 env steps), then one online epoch
    assert of(1024, 2000) == [2, 20]
    assert of(2, 45, 10) == [10, 10, 3, 10]  # 23 control steps: two epochs and a short one
    assert of(4, 80) == [20, 20]  # a whole epoch
    assert of(4, 0) == [20]  # no warm-up


def test_takeovers_feed_the_online_buffer_only_by_default():
    """The paper's routing: the offline half of every batch is the demonstrations."""
    assert config_lib.TrainConfig().interventions_offline is False
    cfg = config_lib.load_config("configs/qc_fql.yaml")
    assert cfg.train.interventions_offline is False


def test_a_resume_given_a_checkpoint_path_continues_in_its_run_directory(
    tmp_path, monkeypatch, capsys
):
    cfg = config_lib.load_config(None, TINY)
    run_dir = tmp_path / "run"
    mngr = checkpoint.manager(run_dir / checkpoint.CHECKPOINT_DIR)
    meta = {"config": config_lib.to_dict(cfg), "seeds": [0], "env_steps": 0}
    for epoch in (1, 2):
        checkpoint.save(mngr, epoch, {"w": jnp.zeros(2)}, meta)
    seen = []
    monkeypatch.setattr(loop, "run", lambda cfg, logger, *a, **k: seen.append(logger.run_dir))
    ckpts = run_dir / checkpoint.CHECKPOINT_DIR
    for path in (run_dir, ckpts, ckpts / "2"):
        assert train.main(["--resume", str(path), "--no-compile-cache"]) == train.EXIT_RESUME
    assert seen == [run_dir] * 3  # outputs and new checkpoints go to the run, not inside it
    assert train.main(["--resume", str(ckpts / "1"), "--no-compile-cache"]) == 2
    assert "last checkpoint (2)" in capsys.readouterr().err


def test_a_walltime_stop_exits_with_the_resume_status(tmp_path, monkeypatch):
    """CLI wiring of --walltime-min (the stop itself: the slow kill-and-resume test)."""
    seen = {}

    def stopped_run(cfg, logger, seeds, resume, walltime_s):
        seen["walltime_s"] = walltime_s
        return None  # what run() returns when it stopped at the walltime

    monkeypatch.setattr(loop, "run", stopped_run)
    argv = ["--no-compile-cache", "--walltime-min", "2", "--set", f"train.run_dir={tmp_path}"]
    assert train.main(argv) == train.EXIT_RESUME
    assert 100 < seen["walltime_s"] <= 120  # counted from the process start
    (run_dir,) = tmp_path.iterdir()
    assert not (run_dir / "final_eval.json").exists()
    with pytest.raises(SystemExit):  # argparse's error for a negative limit
        train.main(["--walltime-min", "-1"])


def _recorded_set(path, spec, lengths, successes, extra_mode=True):
    """A demo set in the on-disk format with the env's observation keys (plus one it lacks)."""
    from iil_jax.data import demo_format

    rng = np.random.default_rng(0)
    if extra_mode:
        spec = {**spec, "unused": ((3,), np.float32)}
    episodes = []
    for n, ok in zip(lengths, successes, strict=True):
        last = np.arange(n) == n - 1
        episodes.append(
            demo_format.Episode(
                obs={k: rng.normal(size=(n, *s)).astype(d) for k, (s, d) in spec.items()},
                final_obs={k: rng.normal(size=s).astype(d) for k, (s, d) in spec.items()},
                action=rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                reward=(last & ok).astype(np.float32),
                terminated=last & ok,
                truncated=last & (not ok),
                intervened=np.zeros(n, bool),
            )
        )
    return demo_format.save(path, episodes, {"note": "test"}, source="human"), episodes


def test_a_recorded_demo_set_is_stage_ones_data(tmp_path, capsys):
    """`train.demos_path`: the first num_demos episodes of a recorded set (a person's, or
    `python -m iil_jax.demos`') fill the offline buffer instead of the demonstrator's."""
    from iil_jax.training import phases

    base = config_lib.load_config(None, TINY)
    spec = phases.protocol(base).env.observation_spec()
    path, episodes = _recorded_set(tmp_path / "demos", spec, (4, 3, 5), (True, False, True))
    cfg = config_lib.load_config(None, [*TINY, f"train.demos_path={path}", "train.num_demos=2"])
    offline, stats = loop.recorded_demos(cfg)
    assert {k: int(v) for k, v in stats.items()} == {
        "train/demo_episodes_seated": 1,
        "train/demo_episodes": 2,
        "train/demo_transitions": 7,
    }
    assert set(offline.data["observations"]) == set(spec)  # the env's keys: as the online buffer's
    np.testing.assert_array_equal(
        offline.data["actions"][:7, 0], np.concatenate([e.action for e in episodes[:2]])
    )
    too_many = config_lib.load_config(
        None, [*TINY, f"train.demos_path={path}", "train.num_demos=4"]
    )
    with pytest.raises(config_lib.ConfigError, match=r"train\.demos_path.*3 episodes.*asks for 4"):
        loop.recorded_demos(too_many)
    argv = ["--no-compile-cache", "--set", f"train.demos_path={tmp_path / 'none'}"]
    assert train.main([*argv, f"train.run_dir={tmp_path / 'runs'}"]) == 2
    assert "train.demos_path" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # refused before any output


@pytest.mark.slow  # ~5 min on 2 CPU cores: records with the demos CLI, then trains on them
def test_demos_recorded_by_the_cli_train_a_run(tmp_path):
    from iil_jax import demos as demos_cli

    out = tmp_path / "demos"
    argv = ["--num", "2", "--num-envs", "2", "--steps", "60", "--out", str(out)]
    assert demos_cli.main(argv) == 0
    run_dir = run_main(
        str(train.DEFAULT_CONFIG),
        [*TINY, "train.online_steps=0", f"train.demos_path={out}"],
        tmp_path / "runs",
    )
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    (demos,) = [r for r in rows if r["stage"] == "demos"]
    assert demos["train/demo_episodes"] == 2 and demos["train/demo_episodes_seated"] == 2
    assert any(r["stage"] == "bc" for r in rows)
