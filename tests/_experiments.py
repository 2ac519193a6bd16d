"""The experiment scripts of `experiments/` as modules, for tests of their parts."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1] / "experiments"


def load(name: str) -> ModuleType:
    """`experiments/<name>.py`, imported (the directory is no package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses (and Flax modules) look their module up there
    spec.loader.exec_module(module)
    return module
