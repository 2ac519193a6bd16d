"""Orbax checkpoints of a training run, and restoring a trained agent from one.

A run directory holds ``checkpoints/<epoch>/`` written by an Orbax ``CheckpointManager``. Each
checkpoint has two items:

    state   the whole `training.TrainState`, all a resumed run needs to continue *exactly*: the
            agent (parameters, target critic, optimiser states, its key, step), the offline and
            online replay buffers, the collector (batched env state, installer memory, chunk
            queues), the epoch counter and the training key; the online buffer is left out when
            ``train.checkpoint_buffer`` is false, which makes checkpoints small but a resumed
            run no longer bit-identical
    meta    JSON: format version, the resolved config, epoch, env steps, seeds, logger totals

Typed PRNG keys are stored as their raw ``uint32`` data and re-wrapped on restore (Orbax's
array handlers take plain arrays). Restoring needs the abstract structure of the state, which the
trainer builds from the saved config with ``jax.eval_shape``, so a checkpoint from a different
config or code version fails with a message naming what does not match, never a silent reshape.
`restore_agent` reads the state's ``agent`` alone, against the abstract agent of the class's own
``create``, so evaluating or exporting a run builds no trainer.

A *policy directory* (`save_policy` / `load_policy`) is what one seed's agent acts with, for
evaluation without the trainer:

    meta.json   format, method, agent kind, the resolved config, and where the agent came from
    agent/      the parameters `sample_actions` reads (the agent's ``acting_paths``: QC-FQL's
                one-step student, SAC's actor), as a flat Orbax item keyed by their paths

The critics, target networks, optimiser states and (for QC-FQL) the flow teacher stay in the
run's checkpoints: a state-mode QC-FQL policy is about a tenth of its agent. Loading restores
against ``jax.eval_shape`` of the agent class's own ``create`` on the env's observation spec (no
replay buffer, batched env state or Stage I program is built) and fills every leaf it did not
keep with NaN (floats) or zeros, so the loaded agent acts exactly as the saved one and cannot be
trained on by mistake: a learner update from it is NaN at once.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from iil_jax import sharding as sharding_lib

FORMAT_VERSION = 3  # 1 kept the agent and the rest of the state as two items
# formats whose agent this version still reads (evaluate, export): 2 differs from 3 only in the
# replay buffers' field names (obs/action/reward, now observations/actions/rewards)
AGENT_FORMATS = (2, FORMAT_VERSION)
CHECKPOINT_DIR = "checkpoints"
POLICY_FORMAT = "iil_jax.policy/2"  # 1 held the whole agent
POLICY_META = "meta.json"
POLICY_AGENT = "agent"
EXPORT_JAX_DIR = "jax"  # where `python -m iil_jax.export` puts the policy directory


class CheckpointError(RuntimeError):
    """A checkpoint is missing, partial, corrupt or from an incompatible config."""


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _raw_leaf(x: Any) -> Any:
    if _is_key(x):
        return jax.random.key_data(x)
    if hasattr(x, "shape") and 0 in x.shape:  # Orbax refuses empty arrays: a 1-element stand-in
        if isinstance(getattr(x, "sharding", None), jax.sharding.NamedSharding):
            # on a mesh, copied to all its devices: a multi-host save takes only global arrays
            where = jax.sharding.NamedSharding(x.sharding.mesh, sharding_lib.REPLICATED)
            return jax.device_put(np.zeros((1,), x.dtype), where)
        return jnp.zeros((1,), x.dtype)
    return x


def to_raw(tree: Any) -> Any:
    """Typed PRNG keys -> their uint32 key data, empty arrays -> 1-element stand-ins."""
    return jax.tree.map(_raw_leaf, tree)


def raw_abstract(abstract: Any) -> Any:
    """The abstract tree `to_raw` produces from a tree shaped like `abstract`."""
    return jax.eval_shape(to_raw, abstract)


def on_this_device(abstract: Any) -> Any:
    """`abstract` (ShapeDtypeStructs) placed on this process's first device, so a checkpoint
    written on another machine (a GPU's topology) restores here (e.g. on a CPU)."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device), abstract)


def from_raw(raw: Any, abstract: Any) -> Any:
    """Inverse of `to_raw`, guided by the abstract (typed) tree."""

    def leaf(r, a):
        if _is_key(a):
            return jax.random.wrap_key_data(r)  # our keys all use the default PRNG impl
        return jnp.zeros(a.shape, a.dtype) if 0 in a.shape else r

    return jax.tree.map(leaf, raw, abstract)


def locate(path: str | Path, step: int | None = None) -> tuple[Path, int | None]:
    """(checkpoints directory, step) of `path`: a run directory, its `checkpoints/`, or one
    checkpoint's `checkpoints/<step>/` (which names the step, unless `step` is given)."""
    path = Path(path)
    if (path / CHECKPOINT_DIR).is_dir():
        return path / CHECKPOINT_DIR, step
    if path.name == CHECKPOINT_DIR and path.is_dir():
        return path, step
    if path.parent.name == CHECKPOINT_DIR and path.is_dir() and path.name.isdigit():
        return path.parent, int(path.name) if step is None else step
    raise CheckpointError(f"{path}: no checkpoints found (expected {path / CHECKPOINT_DIR}/)")


def checkpoint_root(path: str | Path) -> Path:
    """`path` is a run directory, its `checkpoints/` directory or one step's; returns the
    `checkpoints/` directory."""
    return locate(path)[0]


def manager(root: str | Path, max_to_keep: int = 3, read_only: bool = False):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        create=not read_only,
        read_only=read_only,
        # a save must finish before the next epoch donates or mutates the arrays it reads
        enable_async_checkpointing=False,
    )
    handlers = {"state": ocp.PyTreeCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()}
    return ocp.CheckpointManager(Path(root).absolute(), options=options, item_handlers=handlers)


def save(mngr, epoch: int, state: Any, meta: dict[str, Any]) -> None:
    """Writes checkpoint `epoch` of a `TrainState` (atomic: Orbax commits the directory only
    when complete)."""
    import orbax.checkpoint as ocp

    meta = {"format_version": FORMAT_VERSION, "epoch": int(epoch), **meta}
    mngr.save(
        int(epoch),
        args=ocp.args.Composite(
            state=ocp.args.PyTreeSave(to_raw(state)), meta=ocp.args.JsonSave(meta)
        ),
    )
    mngr.wait_until_finished()


def latest_step(root: Path, step: int | None = None) -> int:
    steps = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())
    if not steps:
        raise CheckpointError(f"{root}: holds no finished checkpoint (an interrupted first save?)")
    if step is None:
        return steps[-1]
    if step not in steps:
        raise CheckpointError(f"{root}: no checkpoint {step}; available: {steps}")
    return step


def read_meta(path: str | Path, step: int | None = None, agent_only: bool = False) -> dict:
    """The JSON metadata of the latest (or given) checkpoint under `path`. A checkpoint of
    another format is refused, unless `agent_only` (its agent alone is to be read) and the
    format's agent is still readable (`AGENT_FORMATS`)."""
    import orbax.checkpoint as ocp

    root, step = locate(path, step)
    step = latest_step(root, step)
    mngr = manager(root, read_only=True)
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:
        raise CheckpointError(f"{root / str(step)}: metadata unreadable ({e})") from e
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if version != FORMAT_VERSION and not (agent_only and version in AGENT_FORMATS):
        hint = (
            f" (its agent still loads for python -m iil_jax.evaluate and export; a run resumes "
            f"from format {FORMAT_VERSION} only)"
            if version in AGENT_FORMATS
            else ""
        )
        raise CheckpointError(
            f"{root / str(step)}: checkpoint format {version!r}, this version of iil_jax reads "
            f"format {FORMAT_VERSION}{hint}"
        )
    return meta


def _names(path) -> tuple[str, ...]:
    """A key path as names (dict keys, attribute names, sequence indices)."""

    def name(entry):
        for attr in ("key", "name", "idx"):
            if hasattr(entry, attr):
                return str(getattr(entry, attr))
        return str(entry)

    return tuple(name(e) for e in path)


def _flat_shapes(tree: Any) -> dict[tuple, tuple]:
    """{key path (names/indices): shape} of a tree's array leaves, for any pytree container."""

    # arrays and Orbax's array metadata have a shape and a dtype; a node that merely answers
    # `.shape` is not a leaf (MJX's Data delegates attributes to its impl part, and Warp's has
    # a `shape` property, deprecated on Data: so Data is ruled out before it is asked)
    def is_leaf(x) -> bool:
        if isinstance(x, (dict, mjx.Data)):
            return False
        return hasattr(x, "shape") and hasattr(x, "dtype")

    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_leaf)[0]
    return {_names(path): tuple(x.shape) for path, x in leaves}


def _check_shapes(saved: Any, abstract: Any, what: str, where: Path, part: bool = False) -> None:
    """Compares the leaf paths and shapes Orbax recorded with the abstract tree expected; with
    `part`, only the saved leaves under the abstract tree's top-level names."""
    saved = _flat_shapes(getattr(saved, "tree", saved))
    expected = _flat_shapes(abstract)
    if part:
        tops = {path[0] for path in expected}
        saved = {path: shape for path, shape in saved.items() if path[0] in tops}
    missing, extra = sorted(set(expected) - set(saved)), sorted(set(saved) - set(expected))
    if missing or extra:
        first = "/".join((missing or extra)[0])
        raise CheckpointError(
            f"{where}: the saved {what} does not match what this config builds "
            f"({'missing' if missing else 'unexpected'} {first}; {len(missing)} missing, "
            f"{len(extra)} unexpected leaves): written by another config or version?"
        )
    for path, shape in expected.items():
        if saved[path] != shape:
            raise CheckpointError(
                f"{where}: {what}/{'/'.join(path)} was saved with shape {saved[path]}, this "
                f"config builds {shape}"
            )


def _all_finite(tree: Any) -> bool:
    """Every float leaf of a restored tree is finite (a corrupt file restores as garbage).
    Reduced where the leaves lie, so a state split over several hosts is checked too."""
    floats = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return bool(jax.jit(lambda xs: jnp.all(jnp.array([jnp.isfinite(x).all() for x in xs])))(floats))


def _restore_state(
    path: str | Path, abstract: Any, step: int | None, part: bool, shardings: Any = None
) -> tuple:
    """(raw tree, meta) of the state item of checkpoint `step` (the latest by default),
    restored against the raw abstract tree `abstract`; with `part`, only its top-level names.
    `shardings` (a tree of `NamedSharding`s like `abstract`) places each leaf on a mesh, each
    device reading only its own shards; without it, everything goes to this process's first
    device."""
    import orbax.checkpoint as ocp

    root, step = locate(path, step)
    step = latest_step(root, step)
    meta = read_meta(root, step, agent_only=part)
    mngr = manager(root, read_only=True)
    where = root / str(step)
    try:
        saved = mngr.item_metadata(step)
    except Exception as e:
        raise CheckpointError(f"{where}: unreadable ({e})") from e
    saved = saved.get("state") if hasattr(saved, "get") else None
    if saved is None:
        raise CheckpointError(f"{where}: item 'state' is missing (a partial checkpoint?)")
    _check_shapes(saved, abstract, "state", where, part=part)
    abstract = on_this_device(abstract) if shardings is None else _placed(abstract, shardings)
    args = ocp.args.PyTreeRestore(
        abstract,
        restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
        partial_restore=part,
    )
    try:
        raw = mngr.restore(step, args=ocp.args.Composite(state=args))["state"]
    except Exception as e:
        raise CheckpointError(f"{where}: could not be restored ({str(e).splitlines()[0]})") from e
    if not _all_finite(raw):
        raise CheckpointError(f"{where}: the state holds non-finite values (corrupt checkpoint)")
    return raw, meta


def _placed(raw: Any, shardings: Any) -> Any:
    """The raw abstract tree with each leaf's sharding; the 1-element stand-ins of empty arrays
    (`to_raw`) are copied to every device of the mesh."""

    def leaf(a, s):
        if a.shape == (1,) and s.spec != sharding_lib.REPLICATED:
            s = jax.sharding.NamedSharding(s.mesh, sharding_lib.REPLICATED)
        return jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)

    return jax.tree.map(leaf, raw, shardings)


def restore(
    path: str | Path, abstract_state: Any, step: int | None = None, shardings: Any = None
) -> tuple[Any, dict[str, Any]]:
    """(state, meta) of the latest (or given) checkpoint under `path`: the whole `TrainState`
    a run resumes from. `abstract_state` is its typed tree of `jax.ShapeDtypeStruct` (from
    `jax.eval_shape`, `training.loop.abstract_state`); `shardings`, if given, a like tree of
    `NamedSharding`s to restore onto (a checkpoint written on any device count restores onto
    any other)."""
    # the raw tree has the typed one's structure: a key's sharding serves its key data
    raw, meta = _restore_state(
        path, raw_abstract(abstract_state), step, part=False, shardings=shardings
    )
    return from_raw(raw, abstract_state), meta


def restore_agent(path: str | Path, step: int | None = None) -> tuple[Any, Any]:
    """(config, agent) of the latest (or given) checkpoint of a run directory, without the
    trainer: only the state's ``agent`` is read, against `abstract_policy` of the saved config
    (no buffer, env state or Stage I program is built).

    With a seed sweep the agent carries a leading seed axis; `meta['seeds']` names them."""
    from iil_jax import config as config_lib

    meta = read_meta(path, step, agent_only=True)
    try:
        cfg = config_lib.build_config(meta["config"])
    except (KeyError, config_lib.ConfigError) as e:
        raise CheckpointError(f"{path}: the saved config is not valid for this version: {e}") from e
    abstract = abstract_policy(cfg, len(meta.get("seeds", [0])))
    raw, _ = _restore_state(path, {"agent": raw_abstract(abstract)}, step, part=True)
    return cfg, from_raw(raw["agent"], abstract)


# ---------------------------------------------------------------------------------- policies
def abstract_policy(cfg: Any, num_seeds: int = 1) -> Any:
    """Shapes and dtypes of the agent for `cfg`: ``jax.eval_shape`` of its class's ``create``
    on a batch of one observation of the env's spec (nothing compiles or runs), with a leading
    seed axis for `num_seeds` > 1."""
    from iil_jax.agents import AGENTS
    from iil_jax.envs import ACTION_DIM, WindowInsertionEnv

    # the observation spec depends on obs_mode alone; impl=jax builds without Warp or a GPU
    env = WindowInsertionEnv(dataclasses.replace(cfg.env, impl="jax"))
    example = {
        k: jax.ShapeDtypeStruct((1, *shape), dtype)
        for k, (shape, dtype) in env.observation_spec().items()
    }
    cls = AGENTS[cfg.method["agent"]]

    def create(key, obs):
        return cls.create(key, obs, ACTION_DIM, cfg.agent)

    if num_seeds > 1:
        keys = jax.random.split(jax.random.key(0), num_seeds)
        return jax.eval_shape(jax.vmap(create, in_axes=(0, None)), keys, example)
    return jax.eval_shape(create, jax.random.key(0), example)


def policy_dir(path: str | Path) -> Path | None:
    """The policy directory `path` is (``meta.json`` + ``agent/``) or holds as ``jax/`` (an
    export directory), else None."""
    path = Path(path).absolute()  # Orbax reads a relative path's metadata as missing
    for d in (path, path / EXPORT_JAX_DIR):
        if (d / POLICY_META).is_file():
            return d
    return None


def _acting(raw: Any, paths: tuple[tuple[str, ...], ...]) -> dict[str, Any]:
    """{"a.b.c": leaf} of the leaves of `raw` under any of `paths` (key-path name prefixes)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(raw)[0]:
        names = _names(path)
        if any(names[: len(p)] == p for p in paths):
            out[".".join(names)] = leaf
    return out


def _fill_acting(acting: dict[str, Any], abstract_raw: Any) -> Any:
    """The raw tree shaped like `abstract_raw`: `acting`'s leaves where kept, else NaN/zeros."""

    def leaf(path, a):
        names = ".".join(_names(path))
        if names in acting:
            return acting[names]
        fill = jnp.nan if jnp.issubdtype(a.dtype, jnp.floating) else 0
        return jnp.full(a.shape, fill, a.dtype)

    return jax.tree_util.tree_map_with_path(leaf, abstract_raw)


def save_policy(
    directory: str | Path, cfg: Any, agent: Any, info: dict[str, Any] | None = None
) -> Path:
    """Writes what one seed's `agent` acts with, and its config `cfg`, as a policy directory;
    returns it.

    `info` (JSON-ready: e.g. the run, epoch, env steps and seed it came from) is kept in
    ``meta.json``. A seed sweep's agent is refused: slice one seed first
    (``jax.tree.map(lambda x: x[i], agent)``). An existing policy directory is replaced (the new
    one is written beside it and moved in when complete); any other existing, non-empty
    directory is refused."""
    import orbax.checkpoint as ocp

    from iil_jax import config as config_lib
    from iil_jax.agents import AGENTS

    directory = Path(directory).absolute()
    kind = cfg.method["agent"]
    cls = AGENTS[kind]
    if not isinstance(agent, cls):
        raise CheckpointError(
            f"{directory}: method {cfg.train.method!r} acts with a {cls.__name__}, got a "
            f"{type(agent).__name__}"
        )
    if agent.config != cfg.agent:
        raise CheckpointError(f"{directory}: the agent's own config differs from cfg.agent")
    abstract = raw_abstract(abstract_policy(cfg))
    raw = to_raw(agent)
    got, want = jax.tree.leaves(raw), jax.tree.leaves(abstract)
    if len(got) == len(want) and all(
        np.ndim(g) == len(w.shape) + 1 and np.shape(g)[1:] == w.shape
        for g, w in zip(got, want, strict=True)
    ):
        raise CheckpointError(
            f"{directory}: the agent holds a sweep of {np.shape(got[0])[0]} seeds; save one "
            "seed's agent (jax.tree.map(lambda x: x[i], agent))"
        )
    _check_shapes(raw, abstract, "agent", directory)
    if directory.exists() and any(directory.iterdir()) and policy_dir(directory) != directory:
        raise CheckpointError(f"{directory}: exists and is not a policy directory; not replaced")
    meta = {
        "format": POLICY_FORMAT,
        "method": cfg.train.method,
        "agent": kind,
        "agent_step": int((agent.policy if kind == "flow_bc" else agent).step),
        **(info or {}),
        "config": config_lib.to_dict(cfg),
    }
    staging = directory.with_name(directory.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(staging / POLICY_AGENT, _acting(raw, agent.acting_paths))
        ckptr.wait_until_finished()
    (staging / POLICY_META).write_text(json.dumps(meta, indent=1) + "\n")
    if directory.exists():
        shutil.rmtree(directory)
    staging.rename(directory)
    return directory


def read_policy_meta(path: str | Path) -> dict[str, Any]:
    """``meta.json`` of a policy directory (or of an export directory's ``jax/``)."""
    path = Path(path)
    d = policy_dir(path)
    if d is None:
        raise CheckpointError(
            f"{path / POLICY_META}: missing; a policy directory holds {POLICY_META} and "
            f"{POLICY_AGENT}/ (checkpoint.save_policy, or {EXPORT_JAX_DIR}/ of an export)"
        )
    file = d / POLICY_META
    try:
        meta = json.loads(file.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{file}: unreadable ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != POLICY_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise CheckpointError(
            f"{file}: policy format {got!r}, this version of iil_jax reads {POLICY_FORMAT!r}"
        )
    return meta


def load_policy(path: str | Path) -> tuple[Any, Any]:
    """(config, agent) of a policy directory, or of an export directory's ``jax/``.

    Raises CheckpointError naming the file that is missing, corrupt or does not match."""
    import orbax.checkpoint as ocp

    from iil_jax import config as config_lib

    meta = read_policy_meta(path)
    d = policy_dir(path)
    file, agent_dir = d / POLICY_META, d / POLICY_AGENT
    try:
        cfg = config_lib.build_config(meta["config"])
    except (KeyError, TypeError, config_lib.ConfigError) as e:
        raise CheckpointError(f"{file}: the saved config is not valid for this version: {e}") from e
    if not agent_dir.is_dir():
        raise CheckpointError(f"{agent_dir}: missing (a partial policy directory?)")
    abstract = abstract_policy(cfg)
    abstract_raw = raw_abstract(abstract)
    abstract_acting = _acting(abstract_raw, abstract.acting_paths)
    ckptr = ocp.StandardCheckpointer()
    try:
        saved = ckptr.metadata(agent_dir)
        saved = getattr(saved, "item_metadata", saved)
    except Exception as e:
        raise CheckpointError(f"{agent_dir}: unreadable ({str(e).splitlines()[0]})") from e
    if saved is None or not _flat_shapes(getattr(saved, "tree", saved)):
        raise CheckpointError(f"{agent_dir}: unreadable (its array metadata is missing or corrupt)")
    _check_shapes(saved, abstract_acting, "agent", agent_dir)
    try:
        raw = ckptr.restore(agent_dir, on_this_device(abstract_acting))
    except Exception as e:
        raise CheckpointError(
            f"{agent_dir}: could not be restored ({str(e).splitlines()[0]})"
        ) from e
    agent = from_raw(_fill_acting(raw, abstract_raw), abstract)
    if not _all_finite(raw):
        raise CheckpointError(f"{agent_dir}: holds non-finite values (corrupt)")
    return cfg, agent
