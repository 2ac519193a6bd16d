"""The trainer, data path first: `phases` (the protocol's pure phases of one `TrainState`),
`evaluator` (the one held-out episode loop) and `loop` (jit, cadence, evaluation, checkpoints).
`python -m iil_jax.train` is its command line."""

from iil_jax.training.loop import Phases, compile_phases, run
from iil_jax.training.phases import Protocol, TrainState, protocol

__all__ = ["Phases", "Protocol", "TrainState", "compile_phases", "protocol", "run"]
