"""MJX data as the two implementations lay it out: the contact readout and the per-world
select. Under impl=jax every field of `mjx.Data` is per world; under impl=warp the contacts live
in buffers shared by all worlds (outside vmap) while the constraint rows are per world."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx.warp.types import DATA_NON_VMAP

from iil_jax.envs import scene


def contact_summary(data: mjx.Data, info: scene.SceneInfo) -> tuple[jax.Array, jax.Array]:
    """Normal force (N) on each buck surface, (5,), and the deepest penetration (m, >= 0).

    Every contact in this scene involves the panel. With the pyramidal friction cone a contact's
    normal force is the sum of its 2 (condim - 1) pyramid-edge forces (mju_decodePyramid).
    """
    impl = data._impl
    buck = jnp.asarray(info.buck_geoms)
    if hasattr(impl, "contact"):  # JAX implementation: contacts are per world, static count
        con = impl.contact
        if con.dist.shape[0] == 0:
            return jnp.zeros(len(info.buck_geoms)), jnp.zeros(())
        active = (con.dist < 0) & (jnp.asarray(con.efc_address) >= 0)
        rows = jnp.asarray(con.efc_address)[:, None] + jnp.arange(4)[None, :]
        in_cone = jnp.arange(4)[None, :] < 2 * (jnp.asarray(con.dim)[:, None] - 1)
        edge = impl.efc_force[jnp.clip(rows, 0, impl.efc_force.shape[0] - 1)]
        normal = jnp.where(active, jnp.sum(jnp.where(in_cone, edge, 0.0), axis=1), 0.0)
        on_surface = (con.geom[:, :, None] == buck[None, None, :]).any(axis=1)  # (ncon, 5)
        penetration = jnp.maximum(0.0, -jnp.min(jnp.where(active, con.dist, 0.0)))
        return jnp.sum(normal[:, None] * on_surface, axis=0), penetration
    # Warp implementation: contacts live in arrays shared by all worlds (not vmapped), while the
    # constraint rows are per world; each contact row names its contact through efc__id.
    in_use = jnp.arange(impl.efc__type.shape[-1]) < impl.nefc  # rows past nefc are stale
    is_contact = in_use & (impl.efc__type == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL))
    cid = jnp.where(is_contact, impl.efc__id, 0)
    geom = impl.contact__geom[cid]  # (njmax, 2)
    on_surface = (geom[:, :, None] == buck[None, None, :]).any(axis=1) & is_contact[:, None]
    surface_force = jnp.sum(jnp.where(on_surface, impl.efc__force[:, None], 0.0), axis=0)
    dist = jnp.where(is_contact, impl.contact__dist[cid], 0.0)
    return surface_force, jnp.maximum(0.0, -jnp.min(dist))


def where_data(pred: jax.Array, a: mjx.Data, b: mjx.Data) -> mjx.Data:
    """Per-world `where(pred, a, b)` over Data. Warp keeps some buffers (contacts) shared by all
    worlds and outside vmap; they are per-step scratch, so `b`'s are kept as they are."""
    if hasattr(a._impl, "contact"):  # JAX impl: every field is per world
        return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)
    pick = lambda x, y: jnp.where(pred, x, y)
    impl = {
        f.name: getattr(b._impl, f.name)
        if f.name in DATA_NON_VMAP
        else jax.tree.map(pick, getattr(a._impl, f.name), getattr(b._impl, f.name))
        for f in dataclasses.fields(b._impl)
    }
    public = {
        f.name: jax.tree.map(pick, getattr(a, f.name), getattr(b, f.name))
        for f in dataclasses.fields(b)
        if f.name != "_impl"
    }
    return b.replace(**public, _impl=b._impl.replace(**impl))


def shared_leaves(tree: Any) -> Any:
    """`tree`'s structure with True at the leaves of Warp's buffers shared by all worlds of a
    batch (the contacts and their counters) wherever an impl=warp `mjx.Data` sits in it, False
    elsewhere. `jax.vmap` passes these through unbatched (MJX registers Warp's data so), so a
    value batched over anything else must never be stored in them."""

    def shared(path, _):
        names = [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        return names[-2:-1] == ["_impl"] and names[-1] in DATA_NON_VMAP

    return jax.tree_util.tree_map_with_path(shared, tree)
