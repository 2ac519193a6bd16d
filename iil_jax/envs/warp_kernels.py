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

from iil_jax import config as config_lib
from iil_jax.envs.config import EnvConfig


def start(cfg: EnvConfig) -> subprocess.Popen:
    """Starts the child that builds the Warp modules of `cfg`'s env; its output (Warp's lines
    on each module) goes where this process's goes."""
    # the training process has already taken its share of the accelerator's memory: the child
    # allocates what one world's step needs, no more
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    cmd = [sys.executable, "-m", __name__, json.dumps(config_lib.to_dict(cfg))]
    return subprocess.Popen(cmd, env=env)


def main(argv: list[str] | None = None) -> None:
    from iil_jax.envs.window_insertion import WindowInsertionEnv

    (values,) = sys.argv[1:] if argv is None else argv
    WindowInsertionEnv(config_lib.from_dict(EnvConfig, json.loads(values))).build_warp_kernels()


if __name__ == "__main__":
    main()
