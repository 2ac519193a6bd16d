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


def _import_mjx_quietly() -> None:
    """Imports mujoco.mjx without the lines it prints when warp-lang is not installed.

    mujoco.mjx's warp module tries `import warp` when it is imported and, failing, prints (to
    stdout, not through a logger) "Failed to import warp: ..." and "Failed to import mujoco_warp:
    ...". Without warp-lang that is the expected state of an optional extra (`impl=jax` needs no
    Warp; `python -m iil_jax.train` says which backend it uses and how to get the other), so
    exactly those lines are dropped and any other output of the import is passed on. With
    warp-lang installed nothing is touched: a failure to load it then is a real error, and MJX's
    message stays.
    """
    import contextlib
    import importlib.util
    import io
    import sys

    if "mujoco.mjx" in sys.modules or importlib.util.find_spec("warp") is not None:
        return
    if importlib.util.find_spec("mujoco") is None:
        return  # the import that needs it raises, naming it
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            import mujoco.mjx  # noqa: F401
    finally:
        expected = ("Failed to import warp:", "Failed to import mujoco_warp:")
        rest = [s for s in captured.getvalue().splitlines() if not s.startswith(expected)]
        if rest:
            print("\n".join(rest))


_import_mjx_quietly()
