"""One run over several processes (hosts), with `jax.distributed` (`iil_jax/sharding.py`).

Two CPU processes of 2 devices each, joined through a coordinator on this machine, run the same
`python -m iil_jax.train` command as one 4-device mesh; the suite checks that they train what one
process with 4 devices trains, that only process 0 writes the run's files, and that the
checkpoint their shards were written to restores in one process."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from iil_jax import checkpoint, sharding, train
from iil_jax import config as config_lib
from iil_jax.training import loop

TINY = [
    "train.num_demos=2",
    "train.bc_steps=5",
    "train.warmup_steps=8",
    "train.online_steps=16",
    "train.steps_per_epoch=4",
    "train.updates_per_epoch=2",
    "train.buffer_capacity=400",
    "train.eval_episodes=4",
    "env.num_envs=4",
    "env.horizon=40",
    "agent.actor_hidden_dims=[32,32]",
    "agent.critic_hidden_dims=[32,32]",
    "agent.batch_size=16",
    "mesh.devices=0",
]
CLUSTER_ENV = (*sharding.DISTRIBUTED_ENV, "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")


@pytest.fixture
def no_cluster(monkeypatch):
    for name in CLUSTER_ENV:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_a_single_process_joins_nothing(no_cluster):
    assert sharding.initialize_distributed() is False


def test_a_half_described_cluster_is_refused_naming_what_is_missing(no_cluster, capsys):
    no_cluster.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
    no_cluster.setenv("JAX_PROCESS_ID", "0")
    with pytest.raises(ValueError, match="unset: JAX_NUM_PROCESSES"):
        sharding.initialize_distributed()
    assert train.main(["--set", *TINY]) == 2
    assert "JAX_NUM_PROCESSES" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(run_dir: Path, devices: int, process: int | None = None, port: int = 0):
    env = {k: v for k, v in os.environ.items() if k not in CLUSTER_ENV}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    if process is not None:
        env.update(
            JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
            JAX_NUM_PROCESSES="2",
            JAX_PROCESS_ID=str(process),
        )
    cmd = [sys.executable, "-m", "iil_jax.train", "--no-compile-cache", "--set", *TINY,
           f"train.run_dir={run_dir}"]  # fmt: skip
    log = (run_dir.parent / f"{run_dir.name}-{process or 0}.log").open("w")
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def _rows(run_dir: Path) -> list[dict]:
    (path,) = run_dir.glob("*/metrics.jsonl")
    return [json.loads(line) for line in path.read_text().splitlines() if line]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(two processes' run dir, one process's run dir): the same tiny run of the full method,
    launched together (3 processes, ~8 min on 2 cores)."""
    root = tmp_path_factory.mktemp("distributed")
    two, one = root / "two", root / "one"
    port = _free_port()
    procs = [_launch(two, 2, i, port) for i in (0, 1)] + [_launch(one, 4)]
    codes = [p.wait(timeout=1800) for p in procs]
    logs = {p.name: p.read_text()[-3000:] for p in root.glob("*.log")}
    assert codes == [0, 0, 0], logs
    return two, one


@pytest.mark.slow
def test_two_processes_train_what_one_process_of_four_devices_trains(runs):
    """Same mesh, same programs: collection is the same to float rounding, and the learner's
    cross-process reductions agree with one process's to a few 1e-5 (measured: 2.6e-5 in the
    online critic's minimum Q, everything else below 3e-6)."""
    two, one = (_rows(d) for d in runs)
    assert [(r["stage"], r["step"]) for r in two] == [(r["stage"], r["step"]) for r in one]
    for a, b in zip(two, one, strict=True):
        assert set(a) == set(b)
        for key, x in a.items():
            if key.startswith(("time/", "system/")) or not isinstance(x, int | float):
                continue
            y = b[key]
            if isinstance(x, float) and math.isnan(x):
                assert math.isnan(y), key
                continue
            assert abs(x - y) <= 1e-4 * max(abs(x), 1.0), f"{a['stage']} {key}: {x} vs {y}"


@pytest.mark.slow
def test_only_process_zero_writes_the_run_files(runs):
    two, _ = runs
    (run_dir,) = (p for p in two.iterdir() if p.is_dir())  # one directory, named alike by both
    for name in ("config.yaml", "metrics.jsonl", "metrics.csv", "curves.png", "final_eval.json"):
        assert (run_dir / name).is_file(), name
    assert "final held-out success" in (two.parent / "two-0.log").read_text()
    assert "final held-out success" not in (two.parent / "two-1.log").read_text()


def _worst(a, b) -> float:
    """The largest |a - b| / max(|b|, 1) over two like trees (raw: keys as their data)."""
    pairs = zip(jax.tree.leaves(checkpoint.to_raw(a)), jax.tree.leaves(checkpoint.to_raw(b)),
                strict=True)  # fmt: skip
    return max(
        (float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1.0))) if x.size else 0.0)
        for x, y in ((np.asarray(x, np.float64), np.asarray(y, np.float64)) for x, y in pairs)
    )


@pytest.mark.slow
def test_the_checkpoint_of_two_processes_restores_in_one(runs):
    """Each process wrote its own shards; one process of this suite reads them all back. The
    demonstrations, counters and keys are the one-process run's exactly, the agent to the
    learner's rounding (measured: 4.8e-5). The worlds' state is only finite: contact forces
    magnify that rounding of the policy (measured: 7.5e-3 in the constraint forces)."""
    two, one = (next(p for p in d.iterdir() if p.is_dir()) for d in runs)
    cfg = config_lib.load_config(None, [*TINY[:-1], "mesh.devices=1"])
    abstract = loop.abstract_state(cfg)
    if not cfg.train.checkpoint_buffer:
        abstract = abstract.replace(online=None)
    restored, meta = checkpoint.restore(two, abstract)  # raises unless complete and finite
    reference, _ = checkpoint.restore(one, abstract)
    assert meta["seeds"] == [0] and meta["epoch"] == 2
    for part in ("offline", "epoch", "key"):
        assert _worst(getattr(restored, part), getattr(reference, part)) == 0.0, part
    assert _worst(restored.agent, reference.agent) <= 1e-3
