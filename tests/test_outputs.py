"""Run outputs: metrics files, and TensorBoard event files read back as TFRecords."""

from __future__ import annotations

import importlib.util
import struct

import pytest

from iil_jax import config as config_lib
from iil_jax import train
from iil_jax.outputs import RunLogger

event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")


def _events(directory):
    """Every Event of every event file under `directory`, file by file in creation order."""
    out = []
    for path in sorted(directory.glob("events.out.tfevents.*")):
        data, i, events = path.read_bytes(), 0, []
        while i < len(data):  # TFRecord: length, crc(length), payload, crc(payload)
            (n,) = struct.unpack("<Q", data[i : i + 8])
            events.append(event_pb2.Event.FromString(data[i + 12 : i + 12 + n]))
            i += 12 + n + 4
        out.append(events)
    return out


def _scalars(events):
    return {(v.tag, e.step): v.simple_value for e in events for v in e.summary.value}


def test_tensorboard_events_hold_each_seeds_namespaced_scalars(tmp_path):
    logger = RunLogger(tmp_path, quiet=True, tensorboard=True)
    for step in (0, 100):
        for seed in (0, 3):
            logger.log(
                step, {"train/success_rate": 0.5 + seed + step, "critic/loss": 2.0}, "x", seed
            )
    logger.log(200, {"actor/loss": float("nan"), "note": "text"}, "x", 0)
    logger.close()
    for seed in (0, 3):
        (events,) = _events(tmp_path / "tb" / f"seed{seed}")
        scalars = _scalars(events)
        assert scalars[("train/success_rate", 100)] == pytest.approx(100.5 + seed)
        assert scalars[("critic/loss", 0)] == 2.0
        assert ("time/elapsed_s", 100) in scalars
        # non-finite and non-numeric values are left out, as are the row's own keys
        assert not any(tag in ("actor/loss", "note", "step", "seed") for tag, _ in scalars)


def test_a_resumed_tensorboard_log_purges_events_past_the_checkpoint(tmp_path):
    logger = RunLogger(tmp_path, quiet=True, tensorboard=True)
    logger.log(0, {"train/reward": 0.0}, "x")
    logger.log(10, {"train/reward": 1.0}, "x")
    state = logger.state_dict()  # the checkpoint
    logger.log(20, {"train/reward": 2.0}, "x")  # logged by the killed run after it
    logger.close()
    logger = RunLogger(tmp_path, quiet=True, resume=True, tensorboard=True)
    logger.load_state_dict(state)
    logger.log(20, {"train/reward": 5.0}, "x")
    logger.close()
    first, second = _events(tmp_path / "tb" / "seed0")
    assert _scalars(first)[("train/reward", 20)] == 2.0
    # the resumed writer starts with a purge marker at the step after the checkpoint, which
    # TensorBoard uses to drop the killed run's later events
    starts = [e.step for e in second if e.HasField("session_log")]
    assert starts == [11]
    rewards = {k: v for k, v in _scalars(second).items() if k[0] == "train/reward"}
    assert rewards == {("train/reward", 20): 5.0}


def test_tensorboard_without_tensorboardx_is_rejected_naming_the_key(monkeypatch, capsys, tmp_path):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "tensorboardX" else find_spec(n, *a)
    )
    code = train.main(["--set", "train.tensorboard=true", f"train.run_dir={tmp_path}"])
    assert code == 2 and "train.tensorboard" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before any output
    # a saved config with the key still loads (evaluation, export) without tensorboardX
    assert config_lib.load_config(
        train.DEFAULT_CONFIG, ["train.tensorboard=true"]
    ).train.tensorboard
