"""Wall-clock of the command lines that read a run: `python -m iil_jax.evaluate RUN --episodes N`
and `python -m iil_jax.export RUN --out DIR`, and of restoring the agent alone
(`checkpoint.restore_agent`), each in a fresh process, as a user starts them.

    python experiments/time_cli.py RUN [--checkout DIR] [--episodes 4] [--repeats 2]

`--checkout` runs another copy of the code (e.g. a `git worktree` of an older commit, with a
run it wrote), so two versions are timed on one machine in one sitting. Compiled programs are
not cached between runs (`--no-compile-cache`), so each evaluation compiles as a first one does.
Prints one JSON line per command and repeat.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESTORE = (
    "import sys, time; t = time.perf_counter(); from iil_jax import checkpoint; "
    "checkpoint.restore_agent(sys.argv[1]); print(time.perf_counter() - t)"
)


def timed(argv: list[str], cwd: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(cwd), "JAX_PLATFORMS": "cpu"}
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=cwd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="a run directory (its last checkpoint is read)")
    p.add_argument("--checkout", type=Path, default=Path(__file__).resolve().parents[1])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    run, py = args.run.resolve(), sys.executable
    for i in range(args.repeats):
        with tempfile.TemporaryDirectory() as out:
            commands = {
                "restore_agent": [py, "-c", RESTORE, str(run)],
                "evaluate": [py, "-m", "iil_jax.evaluate", str(run), "--episodes",
                             str(args.episodes), "--no-compile-cache", "--out",
                             str(Path(out) / "eval.json")],
                "export": [py, "-m", "iil_jax.export", str(run), "--out", str(Path(out) / "x")],
            }  # fmt: skip
            for name, argv in commands.items():
                row = {"command": name, "repeat": i, "checkout": str(args.checkout)}
                row["wall_s"] = round(timed(argv, args.checkout), 2)
                print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
