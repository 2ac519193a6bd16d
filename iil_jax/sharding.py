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
"""

from __future__ import annotations

import dataclasses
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

    def validate(self) -> None:
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0: every device), got {self.devices!r}")


def device_count(cfg: MeshConfig) -> int:
    """The mesh size `cfg` asks for, checked against the devices this run has."""
    n = cfg.devices or jax.device_count()
    if n > jax.device_count():
        raise ValueError(
            f"mesh.devices={cfg.devices}: this process sees {jax.device_count()} device(s)"
        )
    return n


def make_mesh(cfg: MeshConfig) -> Mesh | None:
    """The 1-D mesh over the first `device_count(cfg)` devices, or None for one device."""
    n = device_count(cfg)
    if n == 1:
        return None
    return Mesh(np.asarray(jax.devices()[:n]), (AXIS,))


def split(axis: int = 0) -> PartitionSpec:
    """The spec of an array split over the mesh along `axis`."""
    return PartitionSpec(*([None] * axis), AXIS)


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
