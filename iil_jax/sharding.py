"""Worlds, seeds and learner batches over several devices, with JAX's own runtime.

One mesh axis, ``data`` (`AXIS`), over the first ``mesh.devices`` devices:

    a single-seed run      its worlds are split over the devices; so are its online buffer's
                           env columns (each shard's replay rows live with its worlds) and
                           every learner batch (data-parallel updates: XLA all-reduces the
                           gradients); the agent, the demonstrations and the keys are copies
    a seed sweep           its seeds are split over the devices, each seed's run whole on one

The physics of each device's worlds runs under `jax.shard_map`, so every device steps one MJX
batch of its own (one Warp batch per device under ``impl=warp``). Everything else is `jax.jit`
over sharded arrays: the partitioner keeps per-world work on the world's device and inserts the
collectives (batch gathers, gradient and metric reductions). Random draws use JAX's
partitionable threefry, so a sharded run draws what the unsharded one draws.

Several hosts run the same command, one process each (`initialize_distributed` joins them from
the environment). The mesh then spans every process's devices and each array is one global
array: every process runs the same programs on its own shards, `fetch` gathers what the host
reads, `agreed` makes the host-side decisions (time limits) the same everywhere, and only
process 0 writes the run's files (`is_primary`); Orbax writes each process's shards.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "data"
REPLICATED = PartitionSpec()


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Where a run's arrays live. The defaults run on one device, as before sharding existed."""

    devices: int = 1  # devices to shard over: 1 (none), N, or 0 (every device there is)
    force: bool = False  # a mesh on one device too: the sharded programs, to measure their cost

    def validate(self) -> None:
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0: every device), got {self.devices!r}")


# the environment of a multi-process run without a cluster manager (with Slurm or Open MPI,
# JAX reads the job's own variables)
DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize_distributed() -> bool:
    """Joins a run of several processes (hosts) when the environment describes one; returns
    whether it did. Call it before anything touches a device.

    ``JAX_COORDINATOR_ADDRESS=host0:port JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i`` on each host, or
    a Slurm or Open MPI job of more than one task (JAX reads the job's variables)."""
    given = {k: os.environ.get(k) for k in DISTRIBUTED_ENV}
    tasks = max(int(os.environ.get(k) or 1) for k in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"))
    if not any(given.values()) and tasks == 1:
        return False
    if any(given.values()) and not all(given.values()) and tasks == 1:
        missing = [k for k, v in given.items() if not v]
        raise ValueError(f"a multi-process run needs {', '.join(DISTRIBUTED_ENV)}; unset: "
                         f"{', '.join(missing)}")  # fmt: skip
    try:
        num = int(given["JAX_NUM_PROCESSES"]) if given["JAX_NUM_PROCESSES"] else None
        pid = int(given["JAX_PROCESS_ID"]) if given["JAX_PROCESS_ID"] else None
    except ValueError as e:
        raise ValueError(f"JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers ({e})") from e
    # CPU processes exchange their collectives over Gloo (GPUs use NCCL regardless)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(given["JAX_COORDINATOR_ADDRESS"], num, pid)
    return True


def is_primary() -> bool:
    """Whether this process writes the run's files and console lines (process 0)."""
    return jax.process_index() == 0


def fetch(tree: Any) -> Any:
    """A host (numpy) copy of a tree of arrays, also of arrays split over other processes'
    devices (gathered: every process must call it at the same point)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x) if isinstance(x, jax.Array) else x

    return jax.tree.map(one, tree)


def agreed(value: Any) -> Any:
    """Process 0's `value` (a number, a bool or a numpy array of them) on every process:
    host-side decisions, such as stopping at a time limit, must be the same in every process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    out = np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(value)))
    return out.item() if out.ndim == 0 else out


def device_count(cfg: MeshConfig) -> int:
    """The mesh size `cfg` asks for, checked against the devices this run has."""
    n = cfg.devices or jax.device_count()
    if n > jax.device_count():
        raise ValueError(
            f"mesh.devices={cfg.devices}: this process sees {jax.device_count()} device(s)"
        )
    if jax.process_count() > 1 and n != jax.device_count():
        # a process with no device in the mesh would have no part in the run's programs
        raise ValueError(
            f"mesh.devices={cfg.devices}: a run of {jax.process_count()} processes spans all "
            f"{jax.device_count()} devices (mesh.devices=0)"
        )
    return n


def make_mesh(cfg: MeshConfig) -> Mesh | None:
    """The 1-D mesh over the first `device_count(cfg)` devices, or None for one device
    (unless `cfg.force`)."""
    n = device_count(cfg)
    if n == 1 and not cfg.force:
        return None
    return Mesh(np.asarray(jax.devices()[:n]), (AXIS,))


def split(axis: int = 0) -> PartitionSpec:
    """The spec of an array split over the mesh along `axis`."""
    return PartitionSpec(*([None] * axis), AXIS)


def split_unless_empty(x: Any, axis: int = 0) -> PartitionSpec:
    """`split(axis)` for an array with elements; `REPLICATED` for an empty one: a program
    returns an empty array replicated whatever its constraint asked, and a later program that
    was compiled for the asked layout would then compile again for the one it gets."""
    return split(axis) if math.prod(x.shape) else REPLICATED


def named(mesh: Mesh, specs: Any) -> Any:
    """`NamedSharding`s of a tree of `PartitionSpec`s."""
    return jax.tree.map(
        lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, PartitionSpec)
    )


def constrain(mesh: Mesh | None, tree: Any, specs: Any) -> Any:
    """`tree` laid out as `specs` (one `PartitionSpec` for every leaf, or a tree of them like
    `tree`) inside a jitted function; as it is without a mesh."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, named(mesh, specs))
