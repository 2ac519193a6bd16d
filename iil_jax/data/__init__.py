"""The data path: on-device replay with action-chunk sampling and 50/50 offline/online mixing."""

from iil_jax.data.replay import (
    ReplayBuffer,
    gather_chunks,
    init,
    insert,
    insert_sequence,
    sample_chunks,
    sample_flagged,
    sample_mixed,
    transition,
)

__all__ = [
    "ReplayBuffer",
    "gather_chunks",
    "init",
    "insert",
    "insert_sequence",
    "sample_chunks",
    "sample_flagged",
    "sample_mixed",
    "transition",
]
