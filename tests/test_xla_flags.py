"""iil_jax turns XLA:CPU's fusion emitters off on import (iil_jax/__init__.py): set where the
jaxlib has the flag, next to a user's other flags, never over the user's own choice."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib import metadata

import pytest

FLAG = "--xla_cpu_use_fusion_emitters"
JAXLIB = tuple(int(p) for p in metadata.version("jaxlib").split(".")[:2])
HAS_FLAG = (0, 10) <= JAXLIB < (0, 11)  # the versions iil_jax sets it on


def _xla_flags_after_import(preset: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if preset is not None:
        env["XLA_FLAGS"] = preset
    code = "import os, iil_jax; print(os.environ.get('XLA_FLAGS', ''))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.skipif(not HAS_FLAG, reason="only jaxlib 0.10 is known to have the flag")
def test_import_turns_the_emitters_off_and_keeps_other_flags():
    assert _xla_flags_after_import(None) == f"{FLAG}=false"
    flags = _xla_flags_after_import("--xla_cpu_enable_fast_math=false")
    assert flags.split() == ["--xla_cpu_enable_fast_math=false", f"{FLAG}=false"]


def test_a_users_choice_is_left_alone():
    assert _xla_flags_after_import(f"{FLAG}=true") == f"{FLAG}=true"


@pytest.mark.skipif(not HAS_FLAG, reason="only jaxlib 0.10 is known to have the flag")
def test_the_test_process_has_it():
    """conftest imports iil_jax before jax starts a backend, so the tests run with the flag
    (the speed it buys is measured by experiments/bench_compile.py, not asserted here)."""
    assert f"{FLAG}=false" in os.environ.get("XLA_FLAGS", "").split()
