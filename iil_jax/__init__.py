"""iil_jax: installer-in-the-loop RL for window insertion, as a JAX/MJX vectorised trainer."""

import os as _os
from importlib import metadata as _metadata

# XLA:CPU's fusion emitters (its default) regenerate a fused value once per
# element index it is read at. MJX's kinematics fuses the arm's chain of quaternion products into
# one loop, so each level is recomputed ~4x per level below it: 11 ms per call instead of 0.08 ms
# with the classic emitters, and a control step 2-2.7x slower (experiments/RESULTS.md). The
# flag is CPU-only and is left alone where XLA_FLAGS sets it; it is set only on the jaxlib versions
# checked to have it (0.10; 0.11 has no such flag), since XLA aborts on an unknown flag.
_FLAG = "--xla_cpu_use_fusion_emitters"
try:
    _jaxlib = tuple(int(p) for p in _metadata.version("jaxlib").split(".")[:2])
except (_metadata.PackageNotFoundError, ValueError):
    _jaxlib = (0, 0)  # unknown: leave XLA_FLAGS alone
if (0, 10) <= _jaxlib < (0, 11) and _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_FLAG}=false".strip()
