"""impl=warp: Warp's kernel modules built in a process of their own, into Warp's kernel cache,
while the training process traces and compiles its XLA programs.

Warp builds a module at its first launch: code generation in Python, then a C++ or CUDA
compiler, one module after another (87 s at a pixel run's first physics call on a fresh H200
machine). Built on a thread beside XLA's compilation instead, they made a pixel run's compile
row grow from 150 s to 293 s (experiments/RESULTS.md), every program compiling slower; the
code generation holds the GIL that tracing and the compiles also take, the suspected cause.
A child process shares no GIL. It builds the modules with the env's own `build_warp_kernels`
into the same kernel cache (``WARP_CACHE_PATH``, else Warp's default), and the training
process then loads them from there at its first launch.

    python -m iil_jax.envs.warp_kernels '{"impl": "warp", "num_envs": 256, ...}'  # EnvConfig
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax

from iil_jax import config as config_lib
from iil_jax.envs.config import EnvConfig


def build(cfg: EnvConfig, timeout_s: float = 1800.0) -> str:
    """Builds the Warp modules of `cfg`'s env in a child process and waits for it; returns ""
    or what went wrong (the modules then build at their first launch: nothing is lost). The
    child's output (Warp's line on each module) goes where this process's goes."""
    # the training process has already taken its share of the accelerator's memory: the child
    # allocates what one world's step needs, no more; and it keeps its one XLA program in the
    # run's compilation cache, so that a re-run's child starts in seconds
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    if cache := jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    cmd = [sys.executable, "-m", __name__, json.dumps(config_lib.to_dict(cfg))]
    child = subprocess.Popen(cmd, env=env)
    try:
        status = child.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()
        return f"no exit after {timeout_s:.0f} s"
    return f"exit status {status}" if status else ""


def main(argv: list[str] | None = None) -> None:
    from iil_jax.envs.window_insertion import WindowInsertionEnv

    args = sys.argv[1:] if argv is None else argv
    try:
        (values,) = args
        cfg = config_lib.from_dict(EnvConfig, json.loads(values))
    except (ValueError, TypeError, AttributeError) as err:  # JSON, ConfigError, not an object
        usage = "usage: python -m iil_jax.envs.warp_kernels '<EnvConfig as JSON>'"
        raise SystemExit(f"{usage} ({err})") from None
    WindowInsertionEnv(cfg).build_warp_kernels()


if __name__ == "__main__":
    main()
