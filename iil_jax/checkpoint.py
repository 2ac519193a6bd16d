"""Orbax checkpoints of a training run, and restoring a trained agent from one.

A run directory holds ``checkpoints/<epoch>/`` written by an Orbax ``CheckpointManager``. Each
checkpoint has three items:

    agent   the learner pytree (parameters, target critic, optimiser states, its key, step)
    state   everything else a resumed run needs to continue *exactly*: the offline and online
            replay buffers, the collector (batched env state, installer memory, chunk queues)
            and the counters; the online buffer is left out when ``train.checkpoint_buffer`` is
            false, which makes checkpoints small but a resumed run no longer bit-identical
    meta    JSON: format version, the resolved config, epoch, env steps, seeds, logger totals

Typed PRNG keys are stored as their raw ``uint32`` data and re-wrapped on restore (Orbax's
array handlers take plain arrays). Restoring needs the abstract structure of the state, which the
trainer builds from the saved config with ``jax.eval_shape``, so a checkpoint from a different
config or code version fails with a message naming what does not match, never a silent reshape.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

FORMAT_VERSION = 1
CHECKPOINT_DIR = "checkpoints"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, partial, corrupt or from an incompatible config."""


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _raw_leaf(x: Any) -> Any:
    if _is_key(x):
        return jax.random.key_data(x)
    if hasattr(x, "shape") and 0 in x.shape:  # Orbax refuses empty arrays: a 1-element stand-in
        return jnp.zeros((1,), x.dtype)
    return x


def to_raw(tree: Any) -> Any:
    """Typed PRNG keys -> their uint32 key data, empty arrays -> 1-element stand-ins."""
    return jax.tree.map(_raw_leaf, tree)


def raw_abstract(abstract: Any) -> Any:
    """The abstract tree `to_raw` produces from a tree shaped like `abstract`."""
    return jax.eval_shape(to_raw, abstract)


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
    handlers = {
        "agent": ocp.StandardCheckpointHandler(),
        "state": ocp.StandardCheckpointHandler(),
        "meta": ocp.JsonCheckpointHandler(),
    }
    return ocp.CheckpointManager(Path(root).absolute(), options=options, item_handlers=handlers)


def save(mngr, epoch: int, agent: Any, state: Any, meta: dict[str, Any]) -> None:
    """Writes checkpoint `epoch` (atomic: Orbax commits the directory only when complete)."""
    import orbax.checkpoint as ocp

    meta = {"format_version": FORMAT_VERSION, "epoch": int(epoch), **meta}
    mngr.save(
        int(epoch),
        args=ocp.args.Composite(
            agent=ocp.args.StandardSave(to_raw(agent)),
            state=ocp.args.StandardSave(to_raw(state)),
            meta=ocp.args.JsonSave(meta),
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


def read_meta(path: str | Path, step: int | None = None) -> dict[str, Any]:
    """The JSON metadata of the latest (or given) checkpoint under `path`."""
    import orbax.checkpoint as ocp

    root, step = locate(path, step)
    step = latest_step(root, step)
    mngr = manager(root, read_only=True)
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:
        raise CheckpointError(f"{root / str(step)}: metadata unreadable ({e})") from e
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{root / str(step)}: checkpoint format {meta.get('format_version')!r}, this version "
            f"of iil_jax reads format {FORMAT_VERSION}"
        )
    return meta


def _flat_shapes(tree: Any) -> dict[tuple, tuple]:
    """{key path (names/indices): shape} of a tree's array leaves, for any pytree container."""

    def name(entry):
        for attr in ("key", "name", "idx"):
            if hasattr(entry, attr):
                return str(getattr(entry, attr))
        return str(entry)

    # arrays and Orbax's array metadata have a shape and a dtype; a node that merely answers
    # `.shape` is not a leaf (MJX's Data delegates attributes to its impl part, and Warp's has
    # a `shape` property, deprecated on Data: so Data is ruled out before it is asked)
    def is_leaf(x) -> bool:
        if isinstance(x, (dict, mjx.Data)):
            return False
        return hasattr(x, "shape") and hasattr(x, "dtype")

    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_leaf)[0]
    return {tuple(name(e) for e in path): tuple(x.shape) for path, x in leaves}


def _check_shapes(saved: Any, abstract: Any, what: str, where: Path) -> None:
    """Compares the leaf paths and shapes Orbax recorded with the abstract tree expected."""
    saved = _flat_shapes(getattr(saved, "tree", saved))
    expected = _flat_shapes(abstract)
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


def restore(
    path: str | Path, abstract_agent: Any, abstract_state: Any | None, step: int | None = None
) -> tuple[Any, Any, dict[str, Any]]:
    """Restores (agent, state or None, meta) of the latest (or given) checkpoint under `path`.

    `abstract_*` are typed trees of `jax.ShapeDtypeStruct` (from `jax.eval_shape`)."""
    import orbax.checkpoint as ocp

    root, step = locate(path, step)
    step = latest_step(root, step)
    meta = read_meta(root, step)
    mngr = manager(root, read_only=True)
    where = root / str(step)
    items = {"agent": abstract_agent}
    if abstract_state is not None:
        items["state"] = abstract_state
    try:
        saved_meta = mngr.item_metadata(step)
    except Exception as e:
        raise CheckpointError(f"{where}: unreadable ({e})") from e
    for name, abstract in items.items():
        saved = saved_meta.get(name) if hasattr(saved_meta, "get") else None
        if saved is None:
            raise CheckpointError(f"{where}: item '{name}' is missing (a partial checkpoint?)")
        _check_shapes(saved, raw_abstract(abstract), name, where)
    args = {
        name: ocp.args.StandardRestore(raw_abstract(abstract)) for name, abstract in items.items()
    }
    try:
        out = mngr.restore(step, args=ocp.args.Composite(**args))
    except Exception as e:
        raise CheckpointError(f"{where}: could not be restored ({str(e).splitlines()[0]})") from e
    agent = from_raw(out["agent"], abstract_agent)
    state = from_raw(out["state"], abstract_state) if abstract_state is not None else None
    for name, tree in (("agent", agent), ("state", state)):
        if tree is not None and not all(
            np.isfinite(np.asarray(x)).all()
            for x in jax.tree.leaves(to_raw(tree))
            if np.issubdtype(np.asarray(x).dtype, np.floating)
        ):
            raise CheckpointError(f"{where}: {name} holds non-finite values (corrupt checkpoint)")
    return agent, state, meta


def restore_agent(path: str | Path, step: int | None = None) -> tuple[Any, Any]:
    """(config, agent) of the latest (or given) checkpoint of a run directory.

    With a seed sweep the agent carries a leading seed axis; `meta['seeds']` names them."""
    from iil_jax import config as config_lib
    from iil_jax import train

    root, step = locate(path, step)
    step = latest_step(root, step)
    meta = read_meta(root, step)
    try:
        cfg = config_lib.build_config(meta["config"])
    except (KeyError, config_lib.ConfigError) as e:
        raise CheckpointError(f"{path}: the saved config is not valid for this version: {e}") from e
    abstract_agent, _ = train.abstract_train_state(cfg, len(meta.get("seeds", [0])))
    agent, _, _ = restore(root, abstract_agent, None, step)
    return cfg, agent
