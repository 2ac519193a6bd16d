"""`python -m iil_jax.export SOURCE --out DIR [--teacher]`: a trained actor as a plain PyTorch
module, for robot stacks without JAX.

DIR receives

* ``policy.py``: the torch-only module definition (a copy of :mod:`iil_jax.torch_policy`);
* ``policy.safetensors`` (``policy.pt``, a ``torch.save`` state dict, without the
  ``safetensors`` package): float32 weights named after the Flax parameter tree;
* ``policy.json``: what the module needs to be rebuilt (architecture, observation keys and
  shapes, noise size) and what a robot stack needs to act (chunk length, action scaling), plus
  the full config the policy was trained with;
* ``jax/``: the same seed's JAX agent as a policy directory (:func:`iil_jax.checkpoint.
  save_policy`), which `python -m iil_jax.evaluate DIR` evaluates like a run directory.

Exported networks: QC-FQL's one-step student (and, with ``--teacher``, the flow teacher with its
Euler sampler); SAC's tanh-Gaussian actor; flow BC's student and teacher. The weights map by
name: Dense ``kernel [in, out]`` -> ``weight [out, in]``; Conv ``kernel [kh, kw, in, out]`` ->
``weight [out, in, kh, kw]`` (the torch module takes NHWC images and transposes them itself);
LayerNorm / GroupNorm ``scale`` -> ``weight``. When torch is importable the export is checked:
the written directory is loaded back and compared with the JAX actor on random observations.

    python -m iil_jax.export runs/qc_fql-seed0-... --out policy_dir --teacher
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax import config as config_lib
from iil_jax.agents import AGENTS, FlowBCAgent, QCFQLAgent, SACAgent
from iil_jax.envs.config import (
    ACTION_DIM,
    CAMERAS,
    IMAGE_SHAPE,
    PRIVILEGED_DIM,
    PROPRIO_DIM,
    STATE_DIM,
)

FORMAT = "iil_jax.export/1"
PARITY_TOLERANCE = 1e-4  # the export's own check; the tests hold it to 1e-5
ObsSpec = Mapping[str, tuple[tuple[int, ...], Any]]


class ExportError(ValueError):
    """The agent cannot be exported: wrong kind for its config, or parameters that do not fit."""


# ----------------------------------------------------------------------------------------------
# Observation spec and parameter checks
# ----------------------------------------------------------------------------------------------


def default_obs_spec(cfg: config_lib.Config) -> dict[str, tuple[tuple[int, ...], Any]]:
    """The observation the env of ``cfg`` produces (only the keys an actor can consume)."""
    mode, enc = cfg.env.obs_mode, cfg.agent.encoder
    vector = {"state": STATE_DIM, "privileged": PRIVILEGED_DIM}  # the env's key is the mode
    if mode in vector:
        return {mode: ((vector[mode],), jnp.float32)}
    if mode == "pixels":
        spec = {key: (IMAGE_SHAPE, jnp.uint8) for key in CAMERAS if key in enc.image_keys}
        spec[enc.proprio_key] = ((PROPRIO_DIM,), jnp.float32)
        return spec
    raise ExportError(
        f"env.obs_mode={mode!r}: the agents act on 'state', 'privileged' or camera images; "
        "there is no actor to export for this mode"
    )


def _example_obs(spec: ObsSpec, batch: int = 1) -> dict[str, jax.ShapeDtypeStruct]:
    return {k: jax.ShapeDtypeStruct((batch, *shape), dtype) for k, (shape, dtype) in spec.items()}


def _path_str(path: tuple[Any, ...]) -> str:
    return "/".join(str(getattr(p, "key", p)) for p in path)


def _check_params(name: str, params: Any, expected: Any) -> None:
    """Raise :class:`ExportError` naming the first parameter whose name or shape is wrong."""
    got = {_path_str(p): np.shape(x) for p, x in jax.tree_util.tree_leaves_with_path(params)}
    want = {_path_str(p): x.shape for p, x in jax.tree_util.tree_leaves_with_path(expected)}
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or extra:
        raise ExportError(
            f"{name} parameters do not match the config's network: missing {missing[:3]}, "
            f"unexpected {extra[:3]} (was the checkpoint trained with another config or "
            "observation mode?)"
        )
    for path, shape in want.items():
        if tuple(got[path]) != tuple(shape):
            raise ExportError(
                f"{name} parameter {path} has shape {tuple(got[path])}, the config's network "
                f"expects {tuple(shape)}"
            )


def _stacked_seeds(params: Any, expected: Any) -> int | None:
    """Size of a leading seed axis that every leaf has beyond ``expected`` (a sweep), else None."""
    leaves, want = jax.tree.leaves(params), jax.tree.leaves(expected)
    if len(leaves) != len(want) or not leaves:
        return None
    sizes = {
        np.shape(x)[0] if np.ndim(x) == len(w.shape) + 1 else None
        for x, w in zip(leaves, want, strict=True)
    }
    return sizes.pop() if len(sizes) == 1 and None not in sizes else None


def _select_seed(agent: Any, seed_index: int | None, num_seeds: int) -> Any:
    if seed_index is None:
        raise ExportError(
            f"the agent holds a sweep of {num_seeds} seeds; choose one with --seed-index "
            f"(0 .. {num_seeds - 1})"
        )
    if not 0 <= seed_index < num_seeds:
        raise ExportError(f"--seed-index {seed_index} out of range 0 .. {num_seeds - 1}")
    return jax.tree.map(lambda x: x[seed_index] if getattr(x, "ndim", 0) else x, agent)


# ----------------------------------------------------------------------------------------------
# Flax -> torch state dict
# ----------------------------------------------------------------------------------------------


def torch_state_dict(prefix: str, params: Any) -> dict[str, np.ndarray]:
    """Flax ``params`` -> ``{torch name: float32 array}`` in torch layouts.

    ``MLP_0/Dense_1/kernel [in, out]`` -> ``{prefix}.MLP_0.Dense_1.weight [out, in]``; conv
    kernels ``[kh, kw, in, out]`` -> ``[out, in, kh, kw]``; norm ``scale`` -> ``weight``; the
    spatial-embedding ``kernel [H, W, C, F]`` keeps its layout (the torch module uses it as is).
    """
    out = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        names = [str(getattr(p, "key", p)) for p in path]
        module, param = names[:-1], names[-1]
        value = np.array(leaf, np.float32)  # a writable copy, not a view of a JAX buffer
        if param == "kernel" and module[-1].startswith("Conv_"):
            value, param = value.transpose(3, 2, 0, 1), "weight"
        elif param == "kernel" and module[-1].startswith("spatial_"):
            pass
        elif param == "kernel":
            value, param = value.T, "weight"
        elif param == "scale":
            param = "weight"
        out[".".join([prefix, *module, param])] = np.ascontiguousarray(value)
    return out


def encoder_spec(agent_cfg: Any, obs_spec: ObsSpec) -> dict[str, Any]:
    """The torch encoder's constructor arguments (``policy.json['encoder']``)."""
    enc = agent_cfg.encoder
    cameras = [k for k in enc.image_keys if k in obs_spec]
    if not cameras:
        if enc.state_key not in obs_spec:
            raise ExportError(
                f"observation spec {sorted(obs_spec)} has no {enc.state_key!r}, the key the "
                "agent's encoder reads (its config's encoder.state_key)"
            )
        return {
            "mode": "state",
            "state_key": enc.state_key,
            "state_dim": int(obs_spec[enc.state_key][0][-1]),
        }
    shapes = {tuple(obs_spec[k][0]) for k in cameras}
    if len(shapes) != 1:
        raise ExportError(f"cameras {cameras} have different shapes {sorted(shapes)}")
    proprio = obs_spec.get(enc.proprio_key)
    return {
        "mode": "pixels",
        "image_keys": cameras,
        "image_shape": list(shapes.pop()),
        "proprio_key": enc.proprio_key,
        "proprio_dim": int(proprio[0][-1]) if proprio is not None else 0,
        "stem_width": enc.stem_width,
        "stage_widths": list(enc.stage_widths),
        "norm_groups": enc.norm_groups,
        "spatial_features": enc.spatial_features,
        "bottleneck_dim": enc.bottleneck_dim,
        "fusion_dims": list(enc.fusion_dims),
    }


def _flow_networks(
    agent: QCFQLAgent, example: Any, with_student: bool, with_teacher: bool
) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray]]:
    c, d = agent.config, agent.chunk_dim
    common = {
        "hidden_dims": list(c.actor_hidden_dims),
        "out_dim": d,
        "activation": c.activation,
        "layer_norm": c.actor_layer_norm,
    }
    key = jax.random.key(0)
    x = jax.ShapeDtypeStruct((1, d), jnp.float32)
    t = jax.ShapeDtypeStruct((1, 1), jnp.float32)
    networks, state = {}, {}
    if with_student:
        want = jax.eval_shape(agent.actor_net.init, key, example, x)["params"]
        student = agent.standalone_params("actor")
        _check_params("student (params['actor'])", student, want)
        networks["actor"] = {"type": "one_step", **common}
        state.update(torch_state_dict("actor", student))
    if with_teacher:
        want = jax.eval_shape(agent.flow_net.init, key, example, x, t)["params"]
        teacher = agent.standalone_params("flow")
        _check_params("teacher (params['flow'])", teacher, want)
        networks["teacher"] = {"type": "flow", "flow_steps": c.flow_steps, **common}
        state.update(torch_state_dict("teacher", teacher))
    return networks, state


def _sac_networks(
    agent: SACAgent, example: Any
) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray]]:
    c = agent.config
    want = jax.eval_shape(agent.actor_net.init, jax.random.key(0), example)["params"]
    _check_params("SAC actor (params['actor'])", agent.params["actor"], want)
    net = {
        "type": "gaussian",
        "hidden_dims": list(c.hidden_dims),
        "out_dim": agent.act_dim,
        "activation": c.activation,
        "layer_norm": c.layer_norm,
        "log_std_min": c.log_std_min,
        "log_std_max": c.log_std_max,
    }
    return {"actor": net}, torch_state_dict("actor", agent.params["actor"])


# ----------------------------------------------------------------------------------------------
# JAX reference actions (what the export is checked against)
# ----------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=1)
def jax_actions(agent: Any, network: str, obs: Any, noise: jax.Array | None) -> jax.Array:
    """The JAX actor's actions for explicit ``noise`` (``None``: SAC's deterministic mean).

    ``network``: ``'actor'`` (student or SAC actor) or ``'teacher'`` -> ``[N, noise_dim]``.
    Jitted: one compile costs less than running a ResNet op by op.
    """
    if isinstance(agent, FlowBCAgent):
        agent = agent.policy
    if isinstance(agent, SACAgent):
        mean, log_std = agent.actor_net.apply({"params": agent.params["actor"]}, obs)
        return jnp.tanh(mean if noise is None else mean + jnp.exp(log_std) * noise)
    if network == "teacher":
        return agent.euler_sample(agent.standalone_params("flow"), obs, noise)
    student = agent.standalone_params("actor")
    return jnp.clip(agent.actor_net.apply({"params": student}, obs, noise), -1, 1)


def random_obs(spec: ObsSpec, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random observations for parity checks: normal floats, uniform uint8 images."""
    rng = np.random.default_rng(seed)
    obs = {}
    for key, (shape, dtype) in spec.items():
        if np.dtype(dtype) == np.uint8:
            obs[key] = rng.integers(0, 256, (batch, *shape), dtype=np.uint8)
        else:
            obs[key] = rng.standard_normal((batch, *shape)).astype(np.float32)
    return obs


def load_exported(out_dir: str | Path, module_name: str = "exported_policy") -> Any:
    """Import the ``policy.py`` of ``out_dir`` (not this package's copy) and load the policy."""
    spec = importlib.util.spec_from_file_location(module_name, Path(out_dir) / "policy.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.load(out_dir)


def float32_compute(agent: Any) -> Any:
    """The same agent with its pixel backbone and MLPs computing in float32, as the export does.

    A bfloat16 backbone (``encoder.dtype``) or bfloat16 MLPs (``mlp_dtype``, QC-FQL) are a
    training-speed choice over float32 parameters; the exported policy computes in float32, so
    parity is checked against this agent."""
    if isinstance(agent, FlowBCAgent):
        return agent.replace(policy=float32_compute(agent.policy))
    config = agent.config
    changes = {}
    if config.encoder.dtype != "float32":
        changes["encoder"] = dataclasses.replace(config.encoder, dtype="float32")
    if getattr(config, "mlp_dtype", "float32") != "float32":
        changes["mlp_dtype"] = "float32"
    if not changes:
        return agent
    return agent.replace(config=dataclasses.replace(config, **changes))


def _verify(out_dir: Path, agent: Any, spec: dict[str, Any], obs_spec: ObsSpec) -> dict[str, float]:
    """Max |torch - jax| per exported network on two random observations (JAX in float32)."""
    import torch

    agent = float32_compute(agent)
    policy = load_exported(out_dir)
    obs = random_obs(obs_spec, batch=2, seed=1)
    obs_t = {k: torch.from_numpy(v) for k, v in obs.items()}
    noise = np.random.default_rng(2).standard_normal((2, spec["noise_dim"])).astype(np.float32)
    errors = {}
    for name in spec["networks"]:
        cases = [noise, None] if spec["networks"][name]["type"] == "gaussian" else [noise]
        for z in cases:
            # full float32 matmuls: a GPU's default (TF32) is ~1e-3 off, not the export's error
            with jax.default_matmul_precision("highest"):
                want = np.asarray(jax_actions(agent, name, obs, z))
            with torch.no_grad():
                net = getattr(policy, name)
                got = net(obs_t, None if z is None else torch.from_numpy(z)).numpy()
            label = name if z is not None else f"{name}/deterministic"
            errors[label] = float(np.max(np.abs(got - want)))
    bad = {k: v for k, v in errors.items() if not v <= PARITY_TOLERANCE}
    if bad:
        raise ExportError(f"exported torch policy disagrees with the JAX actor: max |diff| {bad}")
    return errors


# ----------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------


def _write_weights(out_dir: Path, state: dict[str, np.ndarray]) -> str:
    if importlib.util.find_spec("safetensors") is not None:
        from safetensors.numpy import save_file

        save_file(state, str(out_dir / "policy.safetensors"), metadata={"format": "pt"})
        return "policy.safetensors"
    if importlib.util.find_spec("torch") is None:
        raise ExportError("writing weights needs `safetensors` or `torch`: pip install safetensors")
    import torch

    torch.save({k: torch.from_numpy(v) for k, v in state.items()}, out_dir / "policy.pt")
    return "policy.pt"


def _agent_kind(cfg: config_lib.Config, agent: Any) -> str:
    """The agent kind of `cfg`'s method; raises ExportError where `agent` is not of it or was
    trained with another config."""
    method = cfg.train.method
    if method not in config_lib.METHODS:
        raise ExportError(f"unknown method {method!r}; known: {', '.join(config_lib.METHODS)}")
    kind = config_lib.METHODS[method]["agent"]
    if not isinstance(agent, AGENTS[kind]):
        raise ExportError(
            f"method {method!r} trains a {AGENTS[kind].__name__}, got "
            f"{type(agent).__name__}; the checkpoint and its config do not belong together"
        )
    if agent.config != cfg.agent:
        raise ExportError(
            "the agent's own config differs from cfg.agent; export with the config it was "
            "trained with"
        )
    return kind


def _action_spec(env: Any, chunk_length: int) -> dict[str, Any]:
    """`policy.json`'s description of the action the exported module emits."""
    return {
        "dim": ACTION_DIM,
        "chunk_length": chunk_length,
        "output_dim": chunk_length * ACTION_DIM,
        "layout": "time-major chunk: [a_t, a_t+1, ...], each a = [dp(3), dr(3), g]",
        "range": [-1.0, 1.0],
        "max_delta_pos_m": env.max_delta_pos,
        "max_delta_rot_deg": env.max_delta_rot_deg,
        "scaling": (
            "dp * max_delta_pos_m (m per axis) and dr * max_delta_rot_deg (deg, rotation "
            "vector per axis) move the suction-face target from its current pose; g > 0 "
            "holds suction"
        ),
        "control_hz": round(1.0 / env.control_dt, 6),
    }


def export_agent(
    cfg: config_lib.Config,
    agent: Any,
    out_dir: str | Path,
    teacher: bool = False,
    *,
    obs_spec: ObsSpec | None = None,
    seed_index: int | None = None,
    verify: bool = True,
    jax_policy: bool = False,
    source_info: dict[str, Any] | None = None,
) -> Path:
    """Write ``policy.py``, the weights and ``policy.json`` for ``agent`` into ``out_dir``.

    ``teacher`` adds QC-FQL's flow teacher (flow BC always carries it). ``obs_spec`` (``{key:
    (shape, dtype)}`` without batch axis) defaults to the observation of ``cfg.env``.
    ``seed_index`` picks one seed of a swept agent. ``verify`` loads the export back with torch
    (when importable) and checks it against the JAX actor. ``jax_policy`` also writes ``jax/``,
    the exported seed's agent as a policy directory, with ``source_info`` (where the agent came
    from) in its ``meta.json``. Returns ``out_dir``.
    """
    method, kind = cfg.train.method, _agent_kind(cfg, agent)
    policy_agent: QCFQLAgent | SACAgent = agent.policy if kind == "flow_bc" else agent
    if policy_agent.act_dim != ACTION_DIM:
        raise ExportError(f"act_dim={policy_agent.act_dim}; the env's action is {ACTION_DIM}-D")
    obs_spec = dict(default_obs_spec(cfg) if obs_spec is None else obs_spec)
    enc = encoder_spec(cfg.agent, obs_spec)
    example = _example_obs(obs_spec)

    # A seed sweep stacks every leaf on a leading axis: detect it against the expected shapes.
    if kind == "sac":
        want = jax.eval_shape(policy_agent.actor_net.init, jax.random.key(0), example)["params"]
    else:
        x = jax.ShapeDtypeStruct((1, policy_agent.chunk_dim), jnp.float32)
        want = jax.eval_shape(policy_agent.actor_net.init, jax.random.key(0), example, x)
        want = want["params"]
    acting = (
        policy_agent.params["actor"] if kind == "sac" else policy_agent.standalone_params("actor")
    )
    num_seeds = _stacked_seeds(acting, want)
    if num_seeds is not None:
        agent = _select_seed(agent, seed_index, num_seeds)
        policy_agent = agent.policy if kind == "flow_bc" else agent

    if kind == "sac":
        networks, state = _sac_networks(policy_agent, example)
        act_with, chunk_length, noise_dim = "actor", 1, policy_agent.act_dim
    else:
        act_with = "actor"
        if kind == "flow_bc" and cfg.agent.act_with == "teacher":
            act_with = "teacher"
        with_teacher = teacher or act_with == "teacher"
        networks, state = _flow_networks(policy_agent, example, True, with_teacher)
        chunk_length, noise_dim = policy_agent.config.horizon, policy_agent.chunk_dim

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = _write_weights(out_dir, state)
    # the Torch module file itself (importing it here would need torch even to export)
    shutil.copyfile(Path(__file__).with_name("torch_policy.py"), out_dir / "policy.py")
    spec = {
        "format": FORMAT,
        "method": method,
        "agent": kind,
        "act_with": act_with,
        "noise_dim": noise_dim,
        "noise": "standard normal [N, noise_dim]; the same draw gives the same actions as JAX",
        "weights": weights,
        "observation": {
            "keys": {
                k: {"shape": list(shape), "dtype": np.dtype(dtype).name}
                for k, (shape, dtype) in obs_spec.items()
            },
            "layout": "as the env gives it: state float32 [N, S]; cameras uint8 [N, H, W, 3]",
            # The agents see the env's observation as is: the state vector is already scaled
            # (cm, units of 5 deg, log forces) by the env, and images are scaled inside the
            # module (x / 255 - 0.5), so there is nothing to apply beforehand.
            "normalization": None,
        },
        "action": _action_spec(cfg.env, chunk_length),
        "encoder": enc,
        # float32 here; training may have run the backbone in bf16 over the same weights
        "trained_backbone_dtype": cfg.agent.encoder.dtype,
        "networks": networks,
        "agent_step": int(policy_agent.step),
        "config": config_lib.to_dict(cfg),
    }
    if num_seeds is not None:
        spec["seed_index"] = seed_index
    if jax_policy:
        # as in `main`: the torch export itself needs no Orbax
        from iil_jax.checkpoint import EXPORT_JAX_DIR, save_policy

        save_policy(out_dir / EXPORT_JAX_DIR, cfg, agent, source_info)
        spec["jax"] = EXPORT_JAX_DIR
    (out_dir / "policy.json").write_text(json.dumps(spec, indent=2) + "\n")
    if verify and importlib.util.find_spec("torch") is not None:
        _verify(out_dir, agent, spec, obs_spec)
    return out_dir


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m iil_jax.export", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("source", help="run directory or checkpoint directory")
    parser.add_argument("--out", required=True, help="directory to write the policy into")
    parser.add_argument("--teacher", action="store_true", help="also export the flow teacher")
    parser.add_argument("--seed-index", type=int, default=None, help="seed of a swept run")
    parser.add_argument("--no-verify", action="store_true", help="skip the torch parity check")
    args = parser.parse_args(argv)

    # Imported here so that the export core works (and is tested) without the checkpoint code.
    from iil_jax.checkpoint import CheckpointError, read_meta, restore_agent

    try:
        cfg, agent = restore_agent(args.source)
        meta = read_meta(args.source, agent_only=True)
        seeds, i = meta.get("seeds", [cfg.train.seed]), args.seed_index or 0
        source = Path(args.source).absolute()  # a run dir, its checkpoints/ or one step's
        run = source.parents[1] if source.parent.name == "checkpoints" else source
        run = run.parent if run.name == "checkpoints" else run
        info = {
            "run": run.name,  # the run directory's name, not where it lay
            "epoch": int(meta["epoch"]),
            "env_steps": int(meta.get("env_steps", 0)),
            "seed": seeds[0] if len(seeds) == 1 else seeds[i] if 0 <= i < len(seeds) else None,
        }
        out = export_agent(
            cfg, agent, args.out, args.teacher, seed_index=args.seed_index,
            verify=not args.no_verify, jax_policy=True, source_info=info,
        )  # fmt: skip
    except (CheckpointError, ExportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    spec = json.loads((out / "policy.json").read_text())
    print(
        f"wrote {out}: {spec['method']} ({', '.join(spec['networks'])}), acting with "
        f"{spec['act_with']}, chunk of {spec['action']['chunk_length']}, weights {spec['weights']}"
        f", JAX agent in {spec['jax']}/"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
