"""One config schema for every method: frozen dataclasses, YAML files, `--set` overrides.

A config file (configs/<method>.yaml) is a nested mapping whose keys are the dataclass fields
below; anything it leaves out keeps its default. Loading checks every key and type and then each
section's `validate()`, so a bad config fails before anything compiles, with the offending key
named, e.g. ``env.num_envs: expected int, got 'many'`` or ``unknown key agent.alpah (valid: ...)``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A config key is unknown, ill-typed or out of range."""


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _section(value: Any, path: str) -> dict[str, Any]:
    """A section's mapping (a copy); None, a section whose keys are all commented out, is empty."""
    value = {} if value is None else value
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: expected a mapping, got {value!r}")
    return dict(value)


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Checks `value` against annotation `tp` (int may stand for float; lists become tuples)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, _section(value, path), path)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(tp):
            if option is type(None) and value is None:
                return None
            try:
                return _coerce(value, option, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{path}: {value!r} matches none of {tp}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{path}[{i}]") for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported annotation {tp}")


def from_dict(cls: type, values: dict[str, Any], path: str = "") -> Any:
    """Builds dataclass `cls` from a (partial) nested mapping, checking keys and types."""
    types_ = _field_types(cls)
    unknown = sorted(set(values) - set(types_))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(f"unknown key {where}{unknown[0]} (valid: {', '.join(sorted(types_))})")
    kwargs = {k: _coerce(v, types_[k], f"{path}.{k}" if path else k) for k, v in values.items()}
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists), for YAML/JSON."""

    def plain(x):
        if dataclasses.is_dataclass(x):
            return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, tuple | list):
            return [plain(v) for v in x]
        return x

    return plain(cfg)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """['agent.alpha=30', 'env.num_envs=8'] -> nested dict; values parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. env.num_envs=8")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw.strip() else ""
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p} is not a section")
        node[parts[-1]] = value
    return out


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; `over` wins."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    with path.open() as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be a mapping")
    return data


def validate_tree(cfg: Any, path: str = "") -> None:
    """Calls `validate()` on every nested section, re-raising with the section path."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            validate_tree(value, f"{path}{f.name}.")
    if hasattr(cfg, "validate"):
        try:
            cfg.validate()
        except ValueError as e:
            msg = str(e)
            # sections name their own fields ("dtype ...") or themselves ("encoder.dtype ...");
            # give the full dotted key unless already there
            head = msg.split("=")[0].split(" ")[0].split(":")[0].split(".")[0]
            parts = path.rstrip(".").split(".") if path else []
            if head in {f.name for f in dataclasses.fields(cfg)}:
                msg = path + msg
            elif parts and head == parts[-1]:
                msg = "".join(f"{p}." for p in parts[:-1]) + msg
            raise ConfigError(msg) from e


# ----------------------------------------------------------------------------- the schema
# Imported late so that `iil_jax.config`'s loader stays usable without the heavy modules.
from iil_jax.agents import AGENT_CONFIGS, QCFQLConfig  # noqa: E402
from iil_jax.envs.config import EnvConfig  # noqa: E402
from iil_jax.installer.config import InstallerConfig  # noqa: E402
from iil_jax.sharding import MeshConfig  # noqa: E402

# Table 2 of the paper: each method is an agent kind plus protocol switches.
METHODS: dict[str, dict[str, Any]] = {
    "bc": {"agent": "flow_bc", "online": False, "interventions": False},
    "hil_serl": {"agent": "sac", "online": True, "interventions": True},
    "fql_h1": {"agent": "qc_fql", "online": True, "interventions": True, "horizon": 1},
    "qc_fql_no_interv": {"agent": "qc_fql", "online": True, "interventions": False},
    "qc_fql": {"agent": "qc_fql", "online": True, "interventions": True},
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The three-stage protocol (paper Sec. 3.2) and the run's bookkeeping."""

    method: str = "qc_fql"  # one of METHODS (Table 2)
    seed: int = 0  # one seed; see `seeds` for a vmapped sweep
    num_demos: int = 20  # Stage I: expert episodes recorded as demonstrations
    demos_path: str = ""  # Stage I from a recorded demo set (`python -m iil_jax.demos`, or a
    # person's, in the format of `iil_jax.data.demo_format`): its first num_demos episodes
    # replace the scripted demonstrator's ("": the demonstrator records them in the run)
    demo_aim: str = "human"  # Stage I expert's aim: "human" (jams and recoveries, multimodal,
    # as the paper's installer) or "perfect" (installer.aim_* as configured)
    bc_steps: int = 2000  # Stage I: behaviour-cloning updates on the demonstrations
    warmup_steps: int = 2000  # Stage II: env steps (all worlds) that fill the buffer, run as
    # ceil(warmup_steps / num_envs) control steps of every world (epochs of steps_per_epoch,
    # the last one cut short)
    warmup_updates: str = "none"  # Stage II updates: "none" (the paper's non-updating warm-up)
    # or "critic" (critic-only updates, updates_per_epoch per epoch, the policy frozen)
    online_steps: int = 100_000  # Stage III: env steps (all worlds) of online learning
    steps_per_epoch: int = 20  # control steps per world in one jitted collection epoch
    updates_per_epoch: int = 20  # gradient updates after each epoch (UTD = this / num_envs*steps)
    buffer_capacity: int = 200_000  # online transitions kept (all worlds together)
    interventions_offline: bool = False  # False (the paper): takeovers go to the online buffer
    # and the offline half of every batch is the demonstrations. True (HIL-SERL-style): the
    # offline half is drawn uniformly over demonstrations plus takeovers
    eval_every: int = 10  # epochs between evaluations (0: only at the end)
    eval_episodes: int = 32  # held-out episodes per evaluation
    eval_seed: int = 1_000_003  # evaluation key, distinct from every training key
    # The final evaluation: this many rounds of eval_episodes, pooled. Round 0 replays the
    # starts of every evaluation during training (the curve's), round r draws fresh ones from
    # eval_seed folded with r. One compiled program serves every round.
    final_eval_rounds: int = 1
    checkpoint_every: int = 10  # epochs between checkpoints (0: only after BC and at the end)
    checkpoint_buffer: bool = True  # keep the online buffer in checkpoints: an exact resume
    time_limit_min: float = 0.0  # stop Stage III (checkpoint, final eval) after this many minutes
    # of wall-clock, compilation included (0: no limit)
    run_dir: str = "runs"  # outputs go to run_dir/<method>-seed<seed>-<time>
    tensorboard: bool = False  # also write TensorBoard event files to run_dir/tb/seed<n>/
    # (needs tensorboardX: the `tb` extra)
    compile_workers: int = 8  # threads that compile the run's programs side by side before
    # Stage I (XLA compiles one program on one core), at most one per core; 0: each program
    # compiles at its first call

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method={self.method!r}; allowed: {', '.join(METHODS)}")
        if self.demo_aim not in ("human", "perfect"):
            raise ValueError(f"demo_aim={self.demo_aim!r}; allowed: human, perfect")
        if self.warmup_updates not in ("none", "critic"):
            raise ValueError(f"warmup_updates={self.warmup_updates!r}; allowed: none, critic")
        positive = (
            "num_demos",
            "steps_per_epoch",
            "buffer_capacity",
            "eval_episodes",
            "final_eval_rounds",
        )
        for key in positive:
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)!r}")
        if self.time_limit_min < 0:
            raise ValueError(f"time_limit_min must be >= 0, got {self.time_limit_min!r}")
        for key in (
            "bc_steps",
            "warmup_steps",
            "online_steps",
            "updates_per_epoch",
            "eval_every",
            "checkpoint_every",
            "compile_workers",
        ):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be >= 0, got {getattr(self, key)!r}")


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run needs. `agent` is the config of METHODS[train.method]['agent']."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    installer: InstallerConfig = dataclasses.field(default_factory=InstallerConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    agent: Any = dataclasses.field(default_factory=QCFQLConfig)
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)

    @property
    def method(self) -> dict[str, Any]:
        return METHODS[self.train.method]


def build_config(values: dict[str, Any]) -> Config:
    """Config from a nested mapping (a YAML file merged with overrides), fully validated."""
    names = [f.name for f in dataclasses.fields(Config)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]} (valid: {', '.join(sorted(names))})")
    sections = {name: _section(values.get(name), name) for name in names}
    train = from_dict(TrainConfig, sections["train"], "train")
    validate_tree(train, "train.")
    method = METHODS[train.method]
    agent_values = sections["agent"]
    if "horizon" in method and "horizon" not in agent_values:
        agent_values["horizon"] = method["horizon"]
    env = from_dict(EnvConfig, sections["env"], "env")
    if env.obs_mode == "privileged":
        # the privileged ablation's vector has its own obs key; the encoder reads it unless told
        nested = agent_values
        if method["agent"] == "flow_bc":  # BC's agent config nests its policy's
            nested = agent_values.setdefault("policy", {})
        encoder = nested.setdefault("encoder", {})
        if isinstance(encoder, dict):
            encoder.setdefault("state_key", "privileged")
    agent = from_dict(AGENT_CONFIGS[method["agent"]], agent_values, "agent")
    cfg = Config(
        env=env,
        installer=from_dict(InstallerConfig, sections["installer"], "installer"),
        train=train,
        agent=agent,
        mesh=from_dict(MeshConfig, sections["mesh"], "mesh"),
    )
    for name in ("env", "installer", "agent", "mesh"):
        validate_tree(getattr(cfg, name), f"{name}.")
    check_mesh(cfg, cfg.mesh.devices)
    if cfg.env.obs_mode == "proprio":  # the env offers it (Gym wrapper); no actor consumes it
        raise ConfigError(
            "env.obs_mode: the agents act on 'state', 'privileged' or 'pixels'; 'proprio' (the "
            "18-D vector alone) is an observation of the env, not one the trainer learns from"
        )
    if "horizon" in method and getattr(cfg.agent, "horizon", None) != method["horizon"]:
        raise ConfigError(f"agent.horizon must be {method['horizon']} for {train.method}")
    key, encoder = encoder_of(cfg)
    pixel_only = (
        ("shared", encoder.shared),
        ("init_from", encoder.init_from),
        ("freeze_backbone", encoder.freeze_backbone),
    )
    for name, value in pixel_only:
        if value and cfg.env.obs_mode != "pixels":
            raise ConfigError(
                f"{key}.{name} needs env.obs_mode=pixels: {cfg.env.obs_mode!r} observations "
                "have no encoder"
            )
    if encoder.freeze_backbone and not encoder.init_from:
        raise ConfigError(
            f"{key}.freeze_backbone keeps a pretrained backbone fixed: set {key}.init_from to "
            "an encoder file (experiments/pretrain_encoder.py), or leave the backbone trainable"
        )
    return cfg


def encoder_of(cfg: Config) -> tuple[str, Any]:
    """(config key, EncoderConfig) of the agent's observation encoder (BC's is its policy's)."""
    if cfg.method["agent"] == "flow_bc":
        return "agent.policy.encoder", cfg.agent.policy.encoder
    return "agent.encoder", cfg.agent.encoder


def check_mesh(cfg: Config, devices: int) -> None:
    """The world batch and every learner batch must split evenly over `devices` (0: not known
    before the run sees its devices; `training.loop` checks again then)."""
    if devices <= 1:
        return
    for key, value in (
        ("env.num_envs", cfg.env.num_envs),
        ("agent.batch_size", cfg.agent.batch_size),
    ):
        if value % devices:
            raise ConfigError(
                f"{key}={value} does not split over mesh.devices={devices}: use a multiple of it"
            )


def load_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """configs/<method>.yaml (or the schema's defaults when None) plus KEY=VALUE overrides."""
    values = load_yaml(path) if path is not None else {}
    return build_config(merge(values, parse_overrides(list(overrides))))
