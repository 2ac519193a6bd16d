"""Run outputs: a live progress line, metrics.jsonl + metrics.csv, and PNG training curves.

Metric names are namespaced (`train/`, `eval/`, `critic/`, `actor/`, `installer/`, `env/`,
`time/`); every row also carries `step` (environment steps, all worlds) and `stage`.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np


def _scalar(v: Any) -> float | int | str:
    if isinstance(v, str):
        return v
    a = np.asarray(v)
    return a.item() if a.size == 1 else float(a.mean())


class RunLogger:
    """Writes every logged row to `run_dir/metrics.jsonl`; `close()` adds the CSV and plots."""

    def __init__(self, run_dir: Path, quiet: bool = False):
        self.run_dir = Path(run_dir)
        self.rows: list[dict[str, Any]] = []
        self._jsonl = (self.run_dir / "metrics.jsonl").open("a")
        self._start = time.perf_counter()
        self._takeover_s = 0.0
        self._quiet = quiet

    def console(self, text: str) -> None:
        if not self._quiet:
            print(text, flush=True)

    def log(self, step: int, metrics: dict[str, Any], stage: str) -> None:
        row = {
            "step": int(step),
            "stage": stage,
            "time/elapsed_s": time.perf_counter() - self._start,
        }
        row.update({k: _scalar(v) for k, v in metrics.items()})
        self.rows.append(row)
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()
        if "eval/success_rate" in row:
            self.console(
                f"[{stage:>8s}] step {step:>9,d}  eval success {row['eval/success_rate']:6.1%}"
                f"  (95% CI {row['eval/success_ci_low']:.0%}-{row['eval/success_ci_high']:.0%},"
                f" {row['eval/episodes']} episodes)"
            )

    def log_collect(
        self,
        step: int,
        out: dict[str, np.ndarray],
        control_dt: float,
        stage: str,
        extra: dict[str, Any] | None = None,
        progress: tuple[int, int] | None = None,
    ) -> None:
        """Summarises a collection epoch's per-step records ((T, B) arrays)."""
        done = out["done"].astype(bool)
        episodes = int(done.sum())
        takeover = float(out["intervened"].sum()) * control_dt
        self._takeover_s += takeover
        metrics = {
            "train/episodes": episodes,
            "train/success_rate": float(out["success"][done].mean()) if episodes else math.nan,
            "train/reward": float(out["reward"].mean()),
            "installer/intervention_rate": float(out["intervened"].mean()),
            "installer/takeover_s": takeover,
            "installer/cumulative_takeover_s": self._takeover_s,
            "env/diverged": int(out["diverged"].sum()),
        }
        for k, v in out.items():
            if k.startswith("installer/"):
                metrics[k] = float(np.mean(v))
        metrics.update(extra or {})
        self.log(step, metrics, stage)
        if progress:
            epoch, total = progress
            elapsed = time.perf_counter() - self._start
            rate = metrics.get("time/env_steps_per_s", float("nan"))
            eta = elapsed / epoch * (total - epoch)
            sr = metrics["train/success_rate"]
            self.console(
                f"[{stage:>8s}] epoch {epoch:>4d}/{total}  step {step:>9,d}  "
                f"train success {sr:6.1%}  interventions "
                f"{metrics['installer/intervention_rate']:5.1%}  {rate:8,.0f} steps/s  "
                f"ETA {eta / 60:5.1f} min"
            )

    def close(self) -> None:
        self._jsonl.close()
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

        def series(key):
            pts = [
                (r["step"], r[key])
                for r in self.rows
                if key in r and not (isinstance(r[key], float) and math.isnan(r[key]))
            ]
            return np.array(pts).T if pts else np.zeros((2, 0))

        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        for key, label in (("eval/success_rate", "held-out"), ("train/success_rate", "training")):
            x, y = series(key)
            axes[0].plot(x, y, marker="o" if key.startswith("eval") else None, label=label)
        axes[0].set(title="success rate", xlabel="environment steps", ylim=(-0.02, 1.02))
        axes[0].legend()
        x, y = series("installer/intervention_rate")
        axes[1].plot(x, y)
        axes[1].set(title="intervention rate", xlabel="environment steps", ylim=(-0.02, 1.02))
        x, y = series("installer/cumulative_takeover_s")
        axes[2].plot(x, np.asarray(y) / 60.0)
        axes[2].set(title="cumulative takeover", xlabel="environment steps", ylabel="minutes")
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(self.run_dir / "curves.png", dpi=110)
        plt.close(fig)
