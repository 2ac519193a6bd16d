"""Helpers over batched pytrees that every layer shares (env, installer, buffer, trainer)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def where_worlds(mask: jax.Array, if_true: Any, if_false: Any) -> Any:
    """Per-world select between two batched pytrees of one structure: ``mask bool[B]`` takes a
    world's (or a batch row's) leaves from `if_true`, else from `if_false`.

    A leaf with no leading axis of size ``B`` (a scalar, or Warp's contact buffers shared by all
    worlds) is taken whole from `if_false`: callers pass the freshly stepped state there, whose
    shared scratch is the current one."""
    n = mask.shape[0]

    def pick(a, b):
        if jnp.ndim(a) == 0 or jnp.shape(a)[0] != n:
            return b
        return jnp.where(mask.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), a, b)

    return jax.tree.map(pick, if_true, if_false)
