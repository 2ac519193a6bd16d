"""Run outputs: a live progress line, metrics.jsonl + metrics.csv, PNG training curves,
(optionally) TensorBoard event files, and the record of the machine a result came from.

Metric names are namespaced (`train/`, `eval/`, `critic/`, `actor/`, `installer/`, `env/`,
`time/`); every row also carries `step` (environment steps, all worlds) and `stage`.
"""

from __future__ import annotations

import collections
import csv
import importlib.metadata
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

# the packages a result depends on (distribution names), recorded with it by `machine`
STACK = ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "warp-lang")


def machine() -> dict[str, str | None]:
    """What a result ran on: the first device and the versions of `STACK` (None: not
    installed), so that a figure read from a run's or an evaluation's files names its card and
    its software."""
    device = jax.devices()[0]
    record: dict[str, str | None] = {
        "device": f"{device.platform} {device.device_kind}",
        "python": platform.python_version(),
    }
    for name in STACK:
        try:
            record[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            record[name] = None
    return record


def _scalar(v: Any) -> float | int | str:
    if isinstance(v, str):
        return v
    a = np.asarray(v)
    return a.item() if a.size == 1 else float(a.mean())


class RunLogger:
    """Writes every logged row to `run_dir/metrics.jsonl`; `close()` adds the CSV and plots.

    In a multi-host run only process 0's logger writes (`primary`); the others keep the same
    rows and totals in memory, so every process checkpoints the same logger state."""

    def __init__(
        self,
        run_dir: Path,
        quiet: bool = False,
        resume: bool = False,
        tensorboard: bool = False,
        primary: bool = True,
    ):
        self.run_dir = Path(run_dir)
        self.primary = primary
        path = self.run_dir / "metrics.jsonl"
        self.rows: list[dict[str, Any]] = []
        if resume and path.is_file():
            self.rows = [json.loads(line) for line in path.read_text().splitlines() if line]
        self._jsonl = self._open("a")
        self._start = time.perf_counter()
        self._elapsed_before = 0.0  # time of the run's earlier sessions (resume)
        self._takeover_s: dict[int, float] = {}  # per seed
        self._quiet = quiet or not primary
        # TensorBoard (optional): one event-file writer per seed, under run_dir/tb/seed<n>/
        self._tensorboard = tensorboard and primary
        self._tb: dict[int, Any] = {}
        self._purge_step: int | None = None  # a resumed run overwrites events past its checkpoint
        # (epoch, time) of the last progress lines: the time left is paced by recent epochs
        self._epoch_marks: collections.deque[tuple[int, float]] = collections.deque(maxlen=11)

    def _open(self, mode: str):
        """metrics.jsonl, or nowhere for a process that does not write the run's files."""
        path = self.run_dir / "metrics.jsonl" if self.primary else Path(os.devnull)
        return path.open(mode if self.primary else "w")

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the logger: rows written so far and running totals."""
        return {
            "rows": len(self.rows),
            "elapsed_s": self._elapsed(),
            "takeover_s": {str(k): v for k, v in self._takeover_s.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Rewinds to a checkpoint: rows logged after it (by a killed run) are dropped, since
        the resumed run logs those epochs again."""
        self.rows = self.rows[: state["rows"]]
        self._jsonl.close()
        with self._open("w") as f:
            f.writelines(json.dumps(r) + "\n" for r in self.rows)
        self._jsonl = self._open("a")
        self._elapsed_before = state["elapsed_s"]
        self._start = time.perf_counter()
        self._takeover_s = {int(k): v for k, v in state["takeover_s"].items()}
        self._purge_step = self.rows[-1]["step"] + 1 if self.rows else 0

    def _elapsed(self) -> float:
        return self._elapsed_before + time.perf_counter() - self._start

    @property
    def elapsed_s(self) -> float:
        """Wall-clock seconds of the run so far, over all its sessions."""
        return self._elapsed()

    def console(self, text: str) -> None:
        if not self._quiet:
            print(text, flush=True)

    def log(self, step: int, metrics: dict[str, Any], stage: str, seed: int = 0) -> dict:
        row = {
            "step": int(step),
            "stage": stage,
            "seed": int(seed),
            "time/elapsed_s": self._elapsed(),
        }
        row.update({k: _scalar(v) for k, v in metrics.items()})
        self.rows.append(row)
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()
        if self._tensorboard:
            self._write_tensorboard(row)
        if "eval/success_rate" in row:
            failures = ", ".join(
                f"{k.split('/')[-1]} {v}"
                for k, v in row.items()
                if k.startswith("eval/failure/") and v
            )
            self.console(
                f"[{stage:>8s}] seed {seed} step {step:>9,d}  eval success "
                f"{row['eval/success_rate']:6.1%}  (95% CI {row['eval/success_ci_low']:.0%}-"
                f"{row['eval/success_ci_high']:.0%}, {row['eval/episodes']} episodes)"
                + (f"  failures: {failures}" if failures else "")
            )
        return row

    def _write_tensorboard(self, row: dict[str, Any]) -> None:
        seed = row["seed"]
        if seed not in self._tb:
            from tensorboardX import SummaryWriter

            # the suffix keeps a resumed session (possibly within the same second) from
            # overwriting the event file of the one before
            self._tb[seed] = SummaryWriter(
                str(self.run_dir / "tb" / f"seed{seed}"),
                purge_step=self._purge_step,
                filename_suffix=f".{time.time_ns()}",
            )
        writer = self._tb[seed]
        for k, v in row.items():
            if "/" in k and isinstance(v, int | float) and math.isfinite(v):
                writer.add_scalar(k, v, row["step"])
        writer.flush()

    def log_collect(
        self,
        step: int,
        out: dict[str, np.ndarray],
        control_dt: float,
        stage: str,
        extra: dict[str, Any] | None = None,
        seed: int = 0,
    ) -> dict:
        """Summarises a collection epoch's per-step records ((T, B) arrays); returns the row.

        train/success_rate counts every ended episode, seated with or without the installer's
        help; train/autonomous_success_rate only those seated with no takeover (the policy's
        own). installer/intervention_rate is per step, installer/episode_takeover_rate the share
        of ended episodes with a takeover; takeover time is in minutes of simulated control."""
        done = out["done"].astype(bool)
        episodes = int(done.sum())
        takeover_min = float(out["intervened"].sum()) * control_dt / 60.0
        self._takeover_s[seed] = self._takeover_s.get(seed, 0.0) + 60.0 * takeover_min
        rate = lambda x: float(np.mean(x[done])) if episodes else math.nan
        metrics = {
            "train/episodes": episodes,
            "train/success_rate": rate(out["success"]),
            "train/reward": float(out["reward"].mean()),
            "installer/intervention_rate": float(out["intervened"].mean()),
            "installer/takeover_min": takeover_min,
            "installer/cumulative_takeover_min": self._takeover_s[seed] / 60.0,
            "env/diverged": int(out["diverged"].sum()),
        }
        if "installer/episode/takeovers" in out:  # at episode ends: that episode's takeovers
            helped = out["installer/episode/takeovers"] > 0
            metrics["train/autonomous_success_rate"] = rate(out["success"] & ~helped)
            metrics["installer/episode_takeover_rate"] = rate(helped)
        for k, v in out.items():
            if k.startswith("installer/episode/"):  # running counts: read where episodes end
                metrics[k] = float(np.mean(v[done])) if episodes else math.nan
            elif k.startswith(("installer/", "env/")):  # per-step rates: their epoch mean
                metrics[k] = float(np.mean(v))
        metrics.update(extra or {})
        return self.log(step, metrics, stage, seed)

    def progress(self, stage: str, epoch: int, total: int, step: int, rows: list[dict]) -> None:
        """One live line per epoch: steps, success and intervention rate (mean over seeds),
        throughput and the time left."""

        def mean(key: str) -> float:
            vals = [r[key] for r in rows if not math.isnan(r[key])]
            return float(np.mean(vals)) if vals else math.nan  # nan: no episode ended yet

        # the recent epochs' pace (evaluations between them included), not the run's: Stage I
        # and compilation inflated it (31 min shown for 78 epochs of 2.5 s on a GPU)
        self._epoch_marks.append((epoch, time.perf_counter()))
        (e0, t0), (e1, t1) = self._epoch_marks[0], self._epoch_marks[-1]
        eta = (t1 - t0) / (e1 - e0) * (total - epoch) if e1 > e0 else math.nan

        def pct(key: str) -> str:
            v = mean(key) if all(key in r for r in rows) else math.nan
            return "   n/a" if math.isnan(v) else f"{v:6.1%}"  # n/a: no episode ended

        self.console(
            f"[{stage:>8s}] epoch {epoch:>4d}/{total}  step {step:>9,d}  "
            f"train success {pct('train/success_rate')} (alone "
            f"{pct('train/autonomous_success_rate')})  "
            f"interventions {mean('installer/intervention_rate'):5.1%}  "
            f"{mean('time/env_steps_per_s'):8,.0f} steps/s  "
            + ("ETA   n/a" if math.isnan(eta) else f"ETA {eta / 60:5.1f} min")
        )

    def close(self) -> None:
        self._jsonl.close()
        for writer in self._tb.values():
            writer.close()
        if not self.primary:
            return
        keys: list[str] = []
        for row in self.rows:
            keys += [k for k in row if k not in keys]
        with (self.run_dir / "metrics.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        self.plot()

    def plot(self) -> None:
        """Fig. 3 of the paper: success and intervention rate against environment steps, and the
        cumulative takeover time."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import EngFormatter, MaxNLocator

        def series(key):
            pts = [
                (r["step"], r[key])
                for r in self.rows
                if key in r and not (isinstance(r[key], float) and math.isnan(r[key]))
            ]
            return np.array(pts).T if pts else np.zeros((2, 0))

        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        for key, label in (
            ("eval/success_rate", "held-out"),
            ("train/success_rate", "training, takeovers helping"),
            ("train/autonomous_success_rate", "training, no takeover"),
        ):
            x, y = series(key)
            axes[0].plot(x, y, marker="o" if key.startswith("eval") else None, label=label)
        axes[0].set(title="success rate", xlabel="environment steps", ylim=(-0.02, 1.02))
        axes[0].legend()
        for key, label in (
            ("installer/intervention_rate", "per step"),
            ("installer/episode_takeover_rate", "episodes with a takeover"),
        ):
            x, y = series(key)
            axes[1].plot(x, y, label=label)
        axes[1].set(title="intervention rate", xlabel="environment steps", ylim=(-0.02, 1.02))
        axes[1].legend()
        x, y = series("installer/cumulative_takeover_min")
        axes[2].plot(x, y)
        axes[2].set(title="cumulative takeover", xlabel="environment steps", ylabel="minutes")
        for ax in axes:
            ax.grid(alpha=0.3)
            # Step counts reach 10^5-10^7: "200k" ticks, few enough not to run into each other.
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.xaxis.set_major_locator(MaxNLocator(5))
        fig.tight_layout()
        fig.savefig(self.run_dir / "curves.png", dpi=110)
        plt.close(fig)
