"""Export to PyTorch: parity of every exported network with its JAX actor, a round trip through a
fresh torch-only process, and clear errors for agents that do not fit their config.

Parameters are perturbed before export: at init the last GroupNorm scale of every block and all
biases are zero, which would hide a wrong conv or bias mapping. Hidden layers are non-square
(96, 64) and images non-square (32 x 40), so a missed transpose cannot pass.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from iil_jax import config as config_lib  # noqa: E402
from iil_jax import export  # noqa: E402
from iil_jax.agents import (  # noqa: E402
    EncoderConfig,
    FlowBCAgent,
    FlowBCConfig,
    QCFQLAgent,
    QCFQLConfig,
    SACAgent,
    SACConfig,
)
from iil_jax.envs import ACTION_DIM, STATE_DIM, EnvConfig  # noqa: E402

TOL = 1e-5
HIDDEN = (96, 64)
SMALL_ENCODER = EncoderConfig(
    stem_width=8, stage_widths=(8, 16), norm_groups=4, spatial_features=2, bottleneck_dim=16,
    fusion_dims=(32,),
)  # fmt: skip
# Two stages: a stride-1 identity block and a stride-2 block with a projection skip (XLA 'SAME'
# pads a stride-2 3x3 conv asymmetrically, which is where a naive torch port goes wrong).
PIXEL_SPEC = {
    "proprio": ((18,), jnp.float32),
    "wrist": ((32, 40, 3), jnp.uint8),
    "side": ((32, 40, 3), jnp.uint8),
}
STATE_SPEC = {"state": ((STATE_DIM,), jnp.float32)}


def perturbed(agent, seed: int):
    """Every parameter moved by N(0, 0.05^2), so that zero-initialised ones matter too, while
    most actions stay inside [-1, 1] (a clipped action would hide any error)."""
    rng = np.random.default_rng(seed)  # numpy: op-by-op jax.random would compile per shape
    params = jax.tree.map(
        lambda x: jnp.asarray(x + 0.05 * rng.standard_normal(x.shape), jnp.float32),
        agent_params(agent),
    )
    if isinstance(agent, FlowBCAgent):
        return agent.replace(policy=agent.policy.replace(params=params))
    return agent.replace(params=params)


def agent_params(agent):
    return agent.policy.params if isinstance(agent, FlowBCAgent) else agent.params


def make(method: str, agent_cfg, spec, seed: int = 0):
    """(config, perturbed agent made by ``create``) for ``method`` on observations ``spec``."""
    kind = config_lib.METHODS[method]["agent"]
    agent_cls = {"qc_fql": QCFQLAgent, "sac": SACAgent, "flow_bc": FlowBCAgent}[kind]
    obs_mode = "pixels" if "wrist" in spec else "state"
    cfg = config_lib.Config(
        env=EnvConfig(obs_mode=obs_mode), train=config_lib.TrainConfig(method=method),
        agent=agent_cfg,
    )  # fmt: skip
    example = {k: jnp.zeros((1, *shape), dtype) for k, (shape, dtype) in spec.items()}
    return cfg, perturbed(create(agent_cls, jax.random.key(seed), example, agent_cfg), seed + 1)


def create(agent_cls, key, example, agent_cfg):
    """``agent_cls.create``, compiled without XLA's optimisation passes: optimising the init
    program of a ResNet agent takes ~40 s on a 2-core CPU, for a program that runs once."""
    lowered = jax.jit(agent_cls.create, static_argnums=(2, 3)).lower(
        key, example, ACTION_DIM, agent_cfg
    )
    return lowered.compile({"xla_backend_optimization_level": 0})(key, example)


def obs_pair(spec, batch: int = 3, seed: int = 0):
    """The same random observation as JAX arrays and as torch tensors."""
    obs = export.random_obs(spec, batch, seed)
    return obs, {k: torch.from_numpy(v) for k, v in obs.items()}


def max_diff(got, want) -> float:
    return float(np.max(np.abs(np.asarray(got) - np.asarray(want))))


def jax_noise(key, shape) -> torch.Tensor:
    """The standard-normal draw the JAX agents make from ``key``, as a torch tensor."""
    return torch.from_numpy(np.array(jax.random.normal(key, shape)))


def assert_mostly_unclipped(actions) -> None:
    """Parity on actions clipped to +-1 would prove nothing."""
    assert np.mean(np.abs(np.asarray(actions)) < 1.0) > 0.4


def exported_qc_pixels(tmp_path_factory, name: str, encoder: EncoderConfig):
    """(config, perturbed pixel QC-FQL agent, its export directory) for ``encoder``."""
    agent_cfg = QCFQLConfig(
        horizon=2, actor_hidden_dims=HIDDEN, critic_hidden_dims=(16,), encoder=encoder
    )
    cfg, agent = make("qc_fql", agent_cfg, PIXEL_SPEC)
    out = tmp_path_factory.mktemp(name)
    export.export_agent(cfg, agent, out, teacher=True, obs_spec=PIXEL_SPEC)
    return cfg, agent, out


@pytest.fixture(scope="module")
def qc_pixels(tmp_path_factory):
    return exported_qc_pixels(tmp_path_factory, "qc_pixels", SMALL_ENCODER)


@pytest.fixture(scope="module")
def qc_pixels_shared(tmp_path_factory):
    """One encoder for teacher, student and critic: the export carries it in both networks."""
    shared = dataclasses.replace(SMALL_ENCODER, shared=True)
    return exported_qc_pixels(tmp_path_factory, "qc_pixels_shared", shared)


@pytest.fixture(scope="module")
def qc_state(tmp_path_factory):
    agent_cfg = QCFQLConfig(horizon=3, actor_hidden_dims=HIDDEN, critic_hidden_dims=(16,))
    cfg, agent = make("qc_fql", agent_cfg, STATE_SPEC)
    out = tmp_path_factory.mktemp("qc_state")
    export.export_agent(cfg, agent, out, teacher=True)
    return cfg, agent, out


@pytest.fixture(scope="module")
def sac_state(tmp_path_factory):
    cfg, agent = make("hil_serl", SACConfig(hidden_dims=HIDDEN), STATE_SPEC)
    out = tmp_path_factory.mktemp("sac_state")
    export.export_agent(cfg, agent, out)
    return cfg, agent, out


@pytest.mark.parametrize("case", ["qc_state", "qc_pixels", "qc_pixels_shared"])
def test_qc_fql_student_and_teacher_match_jax(case, request):
    cfg, agent, out = request.getfixturevalue(case)
    policy = export.load_exported(out)
    spec = PIXEL_SPEC if case.startswith("qc_pixels") else STATE_SPEC
    obs, obs_t = obs_pair(spec, batch=4)
    key = jax.random.key(7)
    # the noise QCFQLAgent.sample_actions / sample_teacher draw from this key
    noise = jax_noise(key, (4, agent.chunk_dim))
    with torch.no_grad():
        student, teacher = policy(obs_t, noise), policy.teacher(obs_t, noise)
    assert_mostly_unclipped(student)
    assert_mostly_unclipped(teacher)
    assert student.shape == (4, cfg.agent.horizon * ACTION_DIM)
    assert max_diff(student, jax.jit(agent.sample_actions)(obs, key)) < TOL
    assert max_diff(teacher, jax.jit(agent.sample_teacher)(obs, key)) < TOL
    # the two networks differ, so the comparisons above cannot pass by accident
    assert max_diff(student, teacher) > 1e-3
    assert policy.chunk(student).shape == (4, cfg.agent.horizon, ACTION_DIM)


def export_bf16(cfg, agent, agent_cfg, out, obs_spec, name):
    """Exports `agent` trained under the bf16 `agent_cfg`; (policy.json, max |torch - agent in
    float32|, max |torch - agent in bf16|) for the student on 4 random observations."""
    agent16 = agent.replace(config=agent_cfg)
    cfg16 = dataclasses.replace(cfg, agent=agent_cfg)
    out = export.export_agent(cfg16, agent16, out, obs_spec=obs_spec)
    policy = export.load_exported(out, name)
    obs, obs_t = obs_pair(obs_spec or STATE_SPEC, batch=4)
    key = jax.random.key(7)
    with torch.no_grad():
        student = policy(obs_t, jax_noise(key, (4, agent.chunk_dim)))
    spec = json.loads((out / "policy.json").read_text())
    to_f32 = max_diff(student, jax.jit(agent.sample_actions)(obs, key))
    return spec, to_f32, max_diff(student, jax.jit(agent16.sample_actions)(obs, key))


def test_bfloat16_trained_agent_exports_its_float32_policy(qc_pixels, tmp_path):
    """A bf16 backbone is a training choice: the export computes in float32 over the same
    weights and matches the agent evaluated in float32, and the bf16 policy only roughly."""
    cfg, agent, _ = qc_pixels
    enc = dataclasses.replace(agent.config.encoder, dtype="bfloat16")
    agent_cfg = dataclasses.replace(agent.config, encoder=enc)
    spec, to_f32, to_bf16 = export_bf16(cfg, agent, agent_cfg, tmp_path, PIXEL_SPEC, "bf16")
    assert spec["trained_backbone_dtype"] == "bfloat16"
    assert to_f32 < TOL
    assert 0 < to_bf16 < 0.1


def test_bfloat16_mlp_agent_exports_its_float32_policy(qc_state, tmp_path):
    """bf16 MLPs (`mlp_dtype`) are a training choice too: the export computes in float32 and
    matches the agent evaluated in float32, and the bf16 agent only roughly."""
    cfg, agent, _ = qc_state
    agent_cfg = dataclasses.replace(agent.config, mlp_dtype="bfloat16")
    _, to_f32, to_bf16 = export_bf16(cfg, agent, agent_cfg, tmp_path, None, "mlp_bf16")
    assert to_f32 < TOL
    assert 0 < to_bf16 < 0.1


def test_sac_actor_matches_jax_deterministic_and_sampled(sac_state):
    _, agent, out = sac_state
    policy = export.load_exported(out)
    obs, obs_t = obs_pair(STATE_SPEC, batch=5)
    key = jax.random.key(3)
    eps = jax_noise(key, (5, ACTION_DIM))
    with torch.no_grad():
        mean_action, sampled = policy(obs_t), policy(obs_t, eps)
    assert max_diff(mean_action, agent.sample_actions(obs, key, deterministic=True)) < TOL
    assert max_diff(sampled, agent.sample_actions(obs, key)) < TOL
    assert max_diff(mean_action, sampled) > 1e-3


def test_flow_bc_acts_with_its_teacher(tmp_path):
    policy_cfg = QCFQLConfig(horizon=2, flow_steps=5, actor_hidden_dims=HIDDEN,
                             critic_hidden_dims=(16,))  # fmt: skip
    cfg, agent = make("bc", FlowBCConfig(policy=policy_cfg), STATE_SPEC, seed=4)
    export.export_agent(cfg, agent, tmp_path)
    spec = json.loads((tmp_path / "policy.json").read_text())
    assert spec["act_with"] == "teacher" and set(spec["networks"]) == {"actor", "teacher"}
    policy = export.load_exported(tmp_path)
    obs, obs_t = obs_pair(STATE_SPEC, batch=3, seed=5)
    key = jax.random.key(11)
    noise = jax_noise(key, (3, 2 * ACTION_DIM))
    with torch.no_grad():
        got = policy(obs_t, noise)
    assert_mostly_unclipped(got)
    assert max_diff(got, agent.sample_actions(obs, key)) < TOL


def test_policy_json_describes_the_deployment(qc_state, sac_state):
    cfg, _, out = qc_state
    spec = json.loads((out / "policy.json").read_text())
    assert spec["method"] == "qc_fql" and spec["act_with"] == "actor"
    assert spec["observation"]["keys"] == {"state": {"shape": [STATE_DIM], "dtype": "float32"}}
    assert spec["observation"]["normalization"] is None
    action = spec["action"]
    assert action["chunk_length"] == 3 and action["output_dim"] == 21
    assert action["max_delta_pos_m"] == 0.025 and action["max_delta_rot_deg"] == 5.0
    assert spec["config"] == config_lib.to_dict(cfg)
    assert spec["weights"] in ("policy.safetensors", "policy.pt")
    assert (out / spec["weights"]).is_file()
    sac = json.loads((sac_state[2] / "policy.json").read_text())
    assert sac["action"]["chunk_length"] == 1 and list(sac["networks"]) == ["actor"]


def test_torch_save_weights_without_safetensors(qc_state, monkeypatch, tmp_path):
    cfg, agent, _ = qc_state
    find_spec = export.importlib.util.find_spec
    monkeypatch.setattr(
        export.importlib.util,
        "find_spec",
        lambda name, *a: None if name == "safetensors" else find_spec(name, *a),
    )
    export.export_agent(cfg, agent, tmp_path)  # verify=True loads it back and checks parity
    assert json.loads((tmp_path / "policy.json").read_text())["weights"] == "policy.pt"
    assert not (tmp_path / "policy.safetensors").exists()


def test_the_exporter_imports_without_torch():
    """Torch is an optional extra: without it an export still writes, unverified."""
    code = "import sys; sys.modules['torch'] = None; import iil_jax.export"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


ROUND_TRIP = textwrap.dedent(
    """
    import json, sys
    import torch
    sys.path.insert(0, sys.argv[1])
    import policy
    pi = policy.load(sys.argv[1])
    inputs = torch.load(sys.argv[2])
    with torch.no_grad():
        out = {"actor": pi(inputs["obs"], inputs["noise"])}
        if hasattr(pi, "teacher"):
            out["teacher"] = pi.teacher(inputs["obs"], inputs["noise"])
    torch.save(out, sys.argv[3])
    heavy = sorted(m for m in ("jax", "flax", "iil_jax", "numpy") if m in sys.modules)
    print(json.dumps({"heavy": heavy, "modules": len(sys.modules)}))
    """
)


@pytest.mark.parametrize("case", ["qc_state", "qc_pixels"])
def test_round_trip_in_a_torch_only_process(case, request, tmp_path):
    _, agent, out = request.getfixturevalue(case)
    spec = PIXEL_SPEC if case == "qc_pixels" else STATE_SPEC
    obs, obs_t = obs_pair(spec, batch=2, seed=9)
    noise = np.random.default_rng(0).standard_normal((2, agent.chunk_dim)).astype(np.float32)
    torch.save({"obs": obs_t, "noise": torch.from_numpy(noise)}, tmp_path / "in.pt")
    proc = subprocess.run(
        [sys.executable, "-c", ROUND_TRIP, str(out), str(tmp_path / "in.pt"),
         str(tmp_path / "out.pt")],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    # torch itself may pull numpy in; JAX, Flax and this package must stay out
    assert not {"jax", "flax", "iil_jax"} & set(loaded["heavy"])
    result = torch.load(tmp_path / "out.pt")
    assert max_diff(result["actor"], export.jax_actions(agent, "actor", obs, noise)) < TOL
    assert max_diff(result["teacher"], export.jax_actions(agent, "teacher", obs, noise)) < TOL


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------


def test_wrong_agent_type_for_the_config(qc_state, tmp_path):
    cfg, agent, _ = qc_state
    sac_cfg = config_lib.Config(
        env=cfg.env, train=config_lib.TrainConfig(method="hil_serl"), agent=SACConfig()
    )
    with pytest.raises(export.ExportError, match="trains a SACAgent, got QCFQLAgent"):
        export.export_agent(sac_cfg, agent, tmp_path)


def test_config_differing_from_the_agent(qc_state, tmp_path):
    cfg, agent, _ = qc_state
    other = config_lib.Config(env=cfg.env, train=cfg.train, agent=QCFQLConfig())
    with pytest.raises(export.ExportError, match=r"differs from cfg\.agent"):
        export.export_agent(other, agent, tmp_path)


def test_params_that_do_not_fit_the_config(qc_state, tmp_path):
    cfg, agent, _ = qc_state
    # a checkpoint whose arrays came from another network size than its saved config says
    wider = QCFQLConfig(horizon=3, actor_hidden_dims=(96, 80), critic_hidden_dims=(16,))
    bad = config_lib.Config(env=cfg.env, train=cfg.train, agent=wider)
    with pytest.raises(export.ExportError, match=r"MLP_0/Dense_1/bias has shape \(64,\)"):
        export.export_agent(bad, agent.replace(config=wider), tmp_path)
    # the observation the config promises is not the one the actor was built for
    spec = {"state": ((STATE_DIM + 1,), jnp.float32)}
    with pytest.raises(export.ExportError, match="Dense_0/kernel has shape"):
        export.export_agent(cfg, agent, tmp_path, obs_spec=spec)


def test_pixel_agent_with_a_state_config(qc_pixels, tmp_path):
    cfg, agent, _ = qc_pixels
    state_cfg = config_lib.Config(env=EnvConfig(), train=cfg.train, agent=cfg.agent)
    with pytest.raises(export.ExportError, match=r"unexpected.*obs_encoder/pixels"):
        export.export_agent(state_cfg, agent, tmp_path)


def test_seed_sweep_needs_a_seed_index_and_exports_that_seed(qc_state, tmp_path):
    cfg, agent, _ = qc_state
    other = perturbed(agent, 7)  # a second seed with different parameters
    sweep = jax.tree.map(lambda a, b: jnp.stack([a, b]), agent, other)
    with pytest.raises(export.ExportError, match="sweep of 2 seeds"):
        export.export_agent(cfg, sweep, tmp_path, verify=False)
    export.export_agent(cfg, sweep, tmp_path, seed_index=1, verify=False)
    assert json.loads((tmp_path / "policy.json").read_text())["seed_index"] == 1
    obs, obs_t = obs_pair(STATE_SPEC, batch=4)
    noise = jax_noise(jax.random.key(3), (4, agent.chunk_dim))
    with torch.no_grad():
        got = export.load_exported(tmp_path)(obs_t, noise)
    assert max_diff(got, export.jax_actions(other, "actor", obs, noise.numpy())) < TOL
    assert max_diff(got, export.jax_actions(agent, "actor", obs, noise.numpy())) > 1e-3


def test_cli_reports_a_checkpoint_error_with_exit_code_2(monkeypatch, capsys, qc_state, tmp_path):
    """The CLI's own logic, with the checkpoint reader replaced by a stand-in."""
    cfg, agent, _ = qc_state

    class CheckpointError(RuntimeError):
        pass

    def restore_agent(path):
        if "missing" in str(path):
            raise CheckpointError(f"{path}: no checkpoint found")
        return cfg, agent

    saved = []
    fake = types.ModuleType("iil_jax.checkpoint")
    fake.CheckpointError, fake.restore_agent = CheckpointError, restore_agent
    fake.read_meta = lambda path, agent_only=False: {"epoch": 4, "env_steps": 80, "seeds": [0]}
    fake.save_policy = lambda directory, cfg, agent, info: saved.append((directory, info))
    fake.EXPORT_JAX_DIR = "jax"
    monkeypatch.setitem(sys.modules, "iil_jax.checkpoint", fake)
    assert export.main(["runs/missing", "--out", str(tmp_path / "a")]) == 2
    assert "error: runs/missing: no checkpoint found" in capsys.readouterr().err
    assert export.main(["runs/ok", "--out", str(tmp_path / "b"), "--no-verify"]) == 0
    assert "acting with actor" in capsys.readouterr().out
    assert (tmp_path / "b" / "policy.py").is_file()
    # and the JAX agent beside it, with where it came from (the run's name, not its path)
    info = {"run": "ok", "epoch": 4, "env_steps": 80, "seed": 0}
    assert saved == [(tmp_path / "b" / "jax", info)]
    assert json.loads((tmp_path / "b" / "policy.json").read_text())["jax"] == "jax"


def test_cli_exports_a_saved_checkpoint(tmp_path, capsys):
    """End to end through the real checkpoint reader: a run directory in, a policy out."""
    from iil_jax import checkpoint

    cfg = config_lib.load_config(
        None,
        ["agent.actor_hidden_dims=[96,64]", "agent.critic_hidden_dims=[16]", "env.num_envs=1"],
    )
    example = {"state": jnp.zeros((1, STATE_DIM)), "proprio": jnp.zeros((1, 18))}
    agent = create(QCFQLAgent, jax.random.key(0), example, cfg.agent)
    run = tmp_path / "run"
    mngr = checkpoint.manager(run / checkpoint.CHECKPOINT_DIR)
    meta = {"config": config_lib.to_dict(cfg), "seeds": [0]}
    checkpoint.save(mngr, 1, {"agent": agent, "offline": {"unused": jnp.zeros(1)}}, meta)

    assert export.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "no checkpoints found" in capsys.readouterr().err
    assert export.main([str(run), "--out", str(tmp_path / "policy"), "--teacher"]) == 0
    policy = export.load_exported(tmp_path / "policy")
    obs, obs_t = obs_pair(STATE_SPEC, batch=2)
    key = jax.random.key(1)
    with torch.no_grad():
        got = policy(obs_t, jax_noise(key, (2, agent.chunk_dim)))
    act = jax.jit(lambda agent, obs, key: agent.sample_actions(obs, key))
    assert max_diff(got, act(agent, obs, key)) < TOL
    # the directory serves JAX users too: jax/ restores the same agent, without the trainer
    loaded_cfg, loaded = checkpoint.load_policy(tmp_path / "policy")
    assert loaded_cfg == cfg
    np.testing.assert_array_equal(act(loaded, obs, key), act(agent, obs, key))
    meta = checkpoint.read_policy_meta(tmp_path / "policy")
    assert (meta["run"], meta["epoch"], meta["seed"]) == ("run", 1, 0)
