"""Run outputs: an epoch's metrics row, and TensorBoard event files read back as TFRecords."""

from __future__ import annotations

import importlib.util
import math
import struct
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from iil_jax import config as config_lib
from iil_jax import outputs, train
from iil_jax.outputs import RunLogger

needs_tb = pytest.mark.skipif(
    importlib.util.find_spec("tensorboardX") is None, reason="tensorboardX (.[tb]) not installed"
)


def test_an_epochs_row_reads_episode_counts_where_episodes_end(tmp_path):
    """One world taken over for its whole 4-step episode (ending at t = 3), then 2 steps of the
    next one: the running counts of the unfinished episode must not enter the row."""
    steps = np.arange(1, 7, dtype=np.float32)[:, None]  # (T=6, B=1)
    running = np.where(steps <= 4, steps, steps - 4)
    out = {
        "done": np.array([0, 0, 0, 1, 0, 0], bool)[:, None],
        "success": np.array([0, 0, 0, 1, 0, 0], bool)[:, None],
        "reward": np.zeros((6, 1)),
        "intervened": np.array([1, 1, 1, 1, 0, 0], bool)[:, None],
        "diverged": np.zeros((6, 1), int),
        "installer/intervened": np.array([1, 1, 1, 1, 0, 0], np.float32)[:, None],
        "installer/episode/steps": running,
        "installer/episode/takeover_s": np.array([0.1, 0.2, 0.3, 0.4, 0, 0])[:, None],
        "installer/episode/takeovers": np.array([1, 1, 1, 1, 0, 0], np.float32)[:, None],
    }
    logger = RunLogger(tmp_path, quiet=True)
    row = logger.log_collect(60, out, control_dt=0.1, stage="online")
    assert row["train/episodes"] == 1 and row["train/success_rate"] == 1.0
    assert row["installer/episode/steps"] == 4.0
    assert row["installer/episode/takeover_s"] == pytest.approx(0.4)
    assert row["installer/takeover_min"] == pytest.approx(0.4 / 60)  # the epoch's takeover
    # seated, but with the installer's help: no autonomous success
    assert row["train/autonomous_success_rate"] == 0.0
    assert row["installer/episode_takeover_rate"] == 1.0
    assert row["installer/intervention_rate"] == pytest.approx(4 / 6)
    out["done"][:] = False  # an epoch in which no episode ends has no episode statistics
    row = logger.log_collect(120, out, control_dt=0.1, stage="online")
    assert math.isnan(row["installer/episode/steps"])
    assert row["installer/cumulative_takeover_min"] == pytest.approx(0.8 / 60)
    assert math.isnan(row["train/autonomous_success_rate"])
    logger.close()


def _events(directory):
    """Every Event of every event file under `directory`, file by file in creation order."""
    from tensorboardX.proto import event_pb2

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


def test_the_time_left_is_paced_by_recent_epochs_not_by_the_setup(tmp_path, monkeypatch, capsys):
    """500 s of Stage I and compilation, then epochs of 2 s: 7 epochs left are 14 s, not the
    19.6 min that the run's mean pace would say."""
    now = [0.0]
    logger = RunLogger(tmp_path)
    monkeypatch.setattr("iil_jax.outputs.time", types.SimpleNamespace(perf_counter=lambda: now[0]))
    keys = ("train/success_rate", "train/autonomous_success_rate", "installer/intervention_rate",
            "time/env_steps_per_s")  # fmt: skip
    row = dict.fromkeys(keys, 0.5)
    for epoch, t in ((1, 500.0), (2, 502.0), (3, 504.0)):
        now[0] = t
        logger.progress("online", epoch, 10, 1000 * epoch, [row])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("ETA   n/a")  # one epoch: no pace yet
    assert lines[1].endswith("ETA   0.3 min") and lines[2].endswith("ETA   0.2 min")
    logger.close()


@needs_tb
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


@needs_tb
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


def test_a_result_records_its_card_and_software():
    """`machine()` goes into a run's final_eval.json and an evaluation's report: a figure read
    from those files names the device and the versions it was measured with (the tiny
    end-to-end runs and the evaluation CLI test check the files)."""
    record = outputs.machine()
    assert record["device"] == f"cpu {jax.devices()[0].device_kind}"
    assert record["jax"] == jax.__version__ and record["python"].startswith("3.")
    assert set(outputs.STACK) <= set(record)
    assert record["mujoco-mjx"] is not None  # a core dependency; warp-lang may be absent


def test_plot_runs_reads_a_runs_curve_and_where_its_time_went(tmp_path):
    """`experiments/plot_runs.py` on the committed H200 pixel run: the numbers RESULTS.md gives
    for it (168 s of demonstrations, 4.2 s per steady epoch's updates, 48.4% at 13.7 min)."""
    from tests._experiments import load

    metrics = "experiments/results/train_qc_fql_pixels_warp_h200_metrics.jsonl"
    runs = load("plot_runs").main(
        [f"h200={metrics}", "--target", "0.4", "--out", f"{tmp_path}/c.png"]
    )
    run = runs["h200"]
    assert [round(e["success"], 3) for e in run["evaluations"]][-1] == 0.484
    assert run["reached"]["stage"] == "final" and round(run["reached"]["minutes"], 1) == 13.7
    t = run["time"]
    assert round(t["stage I demonstrations"]) == 168 and round(t["steady_update_s"], 1) == 4.2
    parts = sum(
        v for k, v in t.items() if k not in ("total",) and not k.startswith(("steady", "online_"))
    )
    assert math.isclose(parts, t["total"])
    assert (tmp_path / "c.png").stat().st_size > 0 and (tmp_path / "c.json").is_file()


def test_the_committed_fast_pixel_run_reads_as_results_md_reports_it(tmp_path):
    """The headline pixel run (H200, 2026-12-24): first evaluation at or above 90% is 99.2% at
    10.2 min, 11.5 ms per update in a steady epoch, and the installer's share of steps falls."""
    import json

    from tests._experiments import load

    metrics = "experiments/results/train_qc_fql_pixels_fast_warp_h200_metrics.jsonl"
    run = load("plot_runs").main([f"fast={metrics}", "--out", f"{tmp_path}/c.png"])["fast"]
    reached = run["reached"]
    assert round(reached["success"], 3) == 0.992 and round(reached["minutes"], 1) == 10.2
    assert reached["env_steps"] == 235_520 and reached["episodes"] == 128
    assert round(run["time"]["steady_update_s"] / 300 * 1e3, 1) == 11.5
    rows = [json.loads(line) for line in Path(metrics).read_text().splitlines()]
    share = [r["installer/intervention_rate"] for r in rows if "installer/intervention_rate" in r]
    assert max(share) > 0.15 and share[-1] < 0.005


def test_the_committed_float32_twin_reads_as_results_md_reports_it(tmp_path):
    """The float32 twin of the headline pixel run (H200, 2026-12-24): 53.9% against bf16's
    17.2% at 81,920 env steps, 90% first passed at 95.3% (10.3 min, 158,720 steps), and updates
    1.40x slower than bf16's in a steady epoch."""
    from tests._experiments import load

    runs = {
        "bf16": "experiments/results/train_qc_fql_pixels_fast_warp_h200_metrics.jsonl",
        "f32": "experiments/results/train_qc_fql_pixels_f32_warp_h200_metrics.jsonl",
    }
    out = load("plot_runs").main(
        [f"{k}={v}" for k, v in runs.items()] + ["--out", f"{tmp_path}/c.png"]
    )
    at = {k: {e["env_steps"]: e["success"] for e in run["evaluations"]} for k, run in out.items()}
    assert round(at["bf16"][81_920], 3) == 0.172 and round(at["f32"][81_920], 3) == 0.539
    reached = out["f32"]["reached"]
    assert round(reached["success"], 3) == 0.953 and round(reached["minutes"], 1) == 10.3
    assert reached["env_steps"] == 158_720 and reached["episodes"] == 128
    ratio = out["f32"]["time"]["steady_update_s"] / out["bf16"]["time"]["steady_update_s"]
    assert round(ratio, 2) == 1.40
