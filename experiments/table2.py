"""Table 2 and Fig. 3 of the paper on this testbed: every method, seeds, one tuning sweep.

Trains each method of Table 2 (`configs/<method>.yaml`) for every setting of the same small
sweep and every seed, with one environment-step budget (`--env-steps`, Stage III; BC gets its
demonstrations only), then writes `OUT/table2.md`, `OUT/table2.json` and `OUT/fig3.png`:

- per method, its best setting (highest mean final held-out success over seeds), the mean over
  seeds with a 95% t-interval, env steps and wall-clock to 90% held-out success, cumulative
  takeover minutes, the final intervention rate, the failure modes, and the paper's number;
- every run of the sweep, listed.

Each run is one `python -m iil_jax.train` process whose run directory lives under
`OUT/runs/<method>/<setting>/<seeds>/`. Re-running the same command resumes: a finished run
(`final_eval.json` present) is kept, an interrupted one continues from its last checkpoint
(`--resume`), and the report covers whatever has finished. A finished run's directory needs
no checkpoints to count: copied without them to another machine, the table goes on there.
The seeds of a setting are one process (`--seeds`: the learners vmapped over seeds, their
worlds folded into one physics batch); `--seeds-per-run K` splits them into processes of K
seeds where one would not fit in memory. `--jobs N` trains N runs at once: on a GPU host they
overlap one run's compilation (CPU) with another's training (GPU); a run that fails does not
stop the others.

    python experiments/table2.py --out experiments/table2 --impl warp --env-steps 500000
    python experiments/table2.py --out experiments/table2 --impl warp --settings utd200 --jobs 5
    python experiments/table2.py --out experiments/table2 --report-only      # tables, figure
    python experiments/table2.py --out t2_try --methods bc,qc_fql --seeds 0,1 \\
        --set env.num_envs=4 qc_fql:agent.batch_size=32 ...                   # a small try
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
# the paper's Table 2 (held-out success, %)
PAPER = {
    "qc_fql": ("Ours (full)", 93.3),
    "hil_serl": ("HIL-SERL", 73.3),
    "qc_fql_no_interv": ("Ours without interventions", 36.7),
    "bc": ("BC", 29.0),
    "fql_h1": ("Flow 1-step TD", 0.0),
}
# the sweep every online method gets: the update-to-data ratio (updates per 20-step epoch of
# all worlds); HIL-SERL also gets its reference code's own setting: gamma 0.97, two critic
# steps per actor step, and every intervened step in the demonstration buffer as well as the
# online one (its actor inserts them into both), so half of each batch is demos and takeovers
SWEEP = {
    "utd200": ("train.updates_per_epoch=200",),
    "utd2000": ("train.updates_per_epoch=2000",),
}
_HIL_SERL_REFERENCE = (
    "train.updates_per_epoch=2000",
    "agent.discount=0.97",
    "agent.critic_actor_ratio=2",
    "train.interventions_offline=true",
)
EXTRA = {
    "hil_serl": {
        "reference": _HIL_SERL_REFERENCE,
        # the same, with its exploration noise scaled to the clearance: at its reference target
        # entropy -|A|/2 the Gaussian's per-dimension std is ~0.15 of the action range, ~3.7 mm
        # per control step against 1 mm of clearance per side; -2|A| makes it ~0.03 (~0.8 mm).
        # Measured on an H100 (RESULTS.md): 0.2% held out against 68.9%, its critic overshooting.
        "reference_ent14": (*_HIL_SERL_REFERENCE, "agent.target_entropy=-14.0"),
    }
}
OFFLINE = {"demos": ()}  # BC: its demonstrations only, one setting
TARGET = 0.9  # success for "steps to 90%"
SHARING = "sharing.json"  # in a run's root: the runs that shared its machine while it trained
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def settings_of(method: str) -> dict[str, tuple[str, ...]]:
    """The sweep's settings for `method`: name -> `--set` overrides."""
    if method == "bc":
        return dict(OFFLINE)
    return {**SWEEP, **EXTRA.get(method, {})}


def plan(methods, seeds, only: set[str] | None = None, per_run: int = 0) -> list[dict]:
    """Every run of the table: method, setting, overrides, the seeds one process trains
    (`per_run` of them, 0: all; `only`: the settings kept, by name; BC's one setting is always
    kept)."""
    per_run = per_run or len(seeds)
    groups = [tuple(seeds[i : i + per_run]) for i in range(0, len(seeds), per_run)]
    runs = []
    for method in methods:
        for setting, overrides in settings_of(method).items():
            if only and method != "bc" and setting not in only:
                continue
            for group in groups:
                name = f"seed{group[0]}" if len(group) == 1 else "seeds" + "_".join(map(str, group))
                key = f"{method}/{setting}/{name}"
                runs.append(dict(method=method, setting=setting, overrides=overrides, seeds=group,
                                 key=key))  # fmt: skip
    return runs


def run_dirs(root: Path) -> list[Path]:
    """The trainer's run directories under one run's root (normally one)."""
    return sorted(p for p in root.glob("*/") if (p / "config.yaml").is_file())


def status(root: Path) -> tuple[str, Path | None]:
    """("done" | "partial" | "new", run directory) of one planned run."""
    for d in run_dirs(root):
        if (d / "final_eval.json").is_file():
            return "done", d
    for d in run_dirs(root):
        if (d / "checkpoints").is_dir() and any((d / "checkpoints").iterdir()):
            return "partial", d
    return "new", None


def note_sharing(root: Path, other: str | None = None, resumed: bool = False) -> None:
    """Adds `other` to the runs of this driver that shared the machine with the run at `root`,
    kept in root/sharing.json (an empty list: none did; a resumed run adds to its record). A
    run resumed without a record (an older driver's) is marked incomplete; other keys of the
    record, such as a note on how it was made, are kept."""
    path = root / SHARING
    record = json.loads(path.read_text()) if path.is_file() else {"shared_with": []}
    if resumed and not path.is_file():
        record["complete"] = False
    record["shared_with"] = sorted(set(record["shared_with"]) | ({other} if other else set()))
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record) + "\n")
    os.replace(tmp, path)  # a reader never sees half a file


def command(run: dict, root: Path, args) -> list[str]:
    """The `python -m iil_jax.train` command of one planned run (a fresh start)."""
    sets = [f"env.impl={args.impl}", f"train.run_dir={root}"]
    if run["method"] != "bc":
        sets.append(f"train.online_steps={args.env_steps}")
    if args.time_limit_min:
        sets.append(f"train.time_limit_min={args.time_limit_min}")
    for item in args.set:  # KEY=VALUE for every run, or METHOD:KEY=VALUE for one method's
        method, _, rest = item.partition(":") if ":" in item.split("=")[0] else ("", "", item)
        if method in ("", run["method"]):
            sets.append(rest)
    sets += list(run["overrides"])  # the sweep's own keys win
    config = ROOT / "configs" / f"{run['method']}.yaml"
    seeds = ",".join(map(str, run["seeds"]))
    return [sys.executable, "-m", "iil_jax.train", "--config", str(config), "--seeds", seeds,
            "--set", *sets]  # fmt: skip


def train_all(runs: list[dict], out: Path, args) -> None:
    """Runs what is missing, `args.jobs` processes at a time, in order; an interrupted run
    resumes from its last checkpoint. A run that fails does not stop the others; the table
    exits with an error naming them once every run has been tried."""
    todo = [r for r in runs if status(out / "runs" / r["key"])[0] != "done"]
    done = len(runs) - len(todo)
    print(f"table2: {done} of {len(runs)} runs done, {len(todo)} to go", flush=True)
    env = dict(os.environ)
    if args.jobs > 1:  # runs sharing one GPU: each takes memory as it needs it, not 75% at once
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    waiting = list(enumerate(todo[: args.max_runs or None]))
    running: list[tuple[dict, Path, subprocess.Popen]] = []
    failed = []
    while waiting or running:
        while waiting and len(running) < args.jobs:
            i, run = waiting.pop(0)
            root = out / "runs" / run["key"]
            state, run_dir = status(root)
            if state == "partial":
                cmd = [sys.executable, "-m", "iil_jax.train", "--resume", str(run_dir)]
            else:
                shutil.rmtree(root, ignore_errors=True)  # a start that never checkpointed
                root.mkdir(parents=True)
                cmd = command(run, root, args)
            print(f"[{i + 1}/{len(todo)}] {run['key']} ({state}): {' '.join(cmd[1:])}", flush=True)
            log = (root / "train.log").open("a")
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
            log.close()  # the child holds its own descriptor
            # first its own record, so a resumed run without one is marked before others add
            note_sharing(root, resumed=state == "partial")
            for other, other_root, _ in running:  # they share the machine from now on
                note_sharing(other_root, run["key"])
                note_sharing(root, other["key"])
            running.append((run, root, proc))
        time.sleep(0.2 if args.jobs == 1 else 5.0)
        for item in [r for r in running if r[2].poll() is not None]:
            running.remove(item)
            run, root, proc = item
            print(f"table2: {run['key']} exited with status {proc.returncode}", flush=True)
            if proc.returncode != 0:
                failed.append(f"{run['key']} (status {proc.returncode}; see {root / 'train.log'})")
    if failed:
        raise SystemExit("table2: failed: " + ", ".join(failed))


# ---------------------------------------------------------------------------------- report
def read_run(run_dir: Path) -> list[dict]:
    """Per seed: final success, curves and the installer's totals, from one run directory."""
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    sharing = run_dir.parent / SHARING
    shared = json.loads(sharing.read_text()) if sharing.is_file() else None
    final = json.loads((run_dir / "final_eval.json").read_text())
    dt = yaml.safe_load((run_dir / "config.yaml").read_text())["env"]["control_dt"]
    card = _card(final.get("machine", {}).get("device"))
    out = []
    for seed, ev in zip(final["seeds"], final["per_seed"], strict=True):
        mine = [m for m in lines if m.get("seed") == seed]
        evals = [(m["step"], m["eval/success_rate"], m["time/elapsed_s"])
                 for m in mine if "eval/success_rate" in m]  # fmt: skip
        # the training epochs' rows (an online evaluation logs a row of its own)
        online = [
            m for m in mine if m.get("stage") == "online" and "installer/intervention_rate" in m
        ]
        reached = [(s, t) for s, v, t in evals if v >= TARGET]
        last = online[-3:]
        by_episode = [(m["step"], r) for m in online if (r := _episode_rate(m, dt)) is not None]
        out.append({
            "seed": seed,
            "card": card,
            "success": ev["eval/success_rate"],
            "after_bc": next(
                (m["eval/success_rate"] for m in mine
                 if m.get("stage") == "after_bc" and "eval/success_rate" in m), None),
            "episodes": ev["eval/episodes"],
            "failures": {k[len("eval/failure/"):]: v for k, v in ev.items()
                         if k.startswith("eval/failure/")},
            "hazards": {k[len("eval/hazard_episodes/"):]: v for k, v in ev.items()
                        if k.startswith("eval/hazard_episodes/")},
            "env_steps": max((m["step"] for m in mine), default=0),
            "wall_min": max((m.get("time/elapsed_s", 0.0) for m in mine), default=0.0) / 60,
            "sharing": shared,  # sharing.json: the driver's other runs beside it (None: unknown)
            "steps_to_target": reached[0][0] if reached else None,
            "min_to_target": reached[0][1] / 60 if reached else None,
            "takeover_min": online[-1].get("installer/cumulative_takeover_min") if online else None,
            "final_intervention_rate": (
                float(np.mean([m["installer/intervention_rate"] for m in last])) if last else None
            ),
            # the paper's Table 2 rates are "computed during training": the training episodes
            # that ended in the last 3 epochs, seated by the policy alone / with takeovers
            "train_success_alone": _mean([m.get("train/autonomous_success_rate") for m in last]),
            "train_success": _mean([m.get("train/success_rate") for m in last]),
            "curve_success": [(s, v) for s, v, _ in evals],
            "curve_intervention": [(m["step"], m["installer/intervention_rate"]) for m in online],
            "curve_intervention_episodes": by_episode,
            "curve_train_alone": [(m["step"], r) for m in online  # epochs with ended episodes
                                  if _finite(r := m.get("train/autonomous_success_rate"))],
        })  # fmt: skip
    return out


def _card(device: str | None) -> str:
    """ "H100" from "gpu NVIDIA H100 80GB HBM3", "cpu" from "cpu cpu"; "?" for a run that
    predates the trainer's record of its machine."""
    if not device:
        return "?"
    platform, _, kind = device.partition(" ")
    if platform == "cpu":
        return "cpu"
    words = kind.replace("NVIDIA", "").split()
    return words[0] if words else platform


def _episode_rate(row: dict, control_dt: float) -> float | None:
    """The share of steps the installer drove in the episodes that ended in an epoch (their
    takeover seconds over their length), or None where none ended. The epoch's share of steps
    depends on where the worlds are in their episodes: in the first epochs every world is in its
    first seconds, before a stall can be called. This one has a bias of its own: the first
    episodes to end are the short ones."""
    steps, takeover_s = row.get("installer/episode/steps"), row.get("installer/episode/takeover_s")
    if steps is None or takeover_s is None or not (math.isfinite(steps) and steps > 0):
        return None
    return takeover_s / (control_dt * steps)


def interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval over seeds (the interval is the mean alone for one seed)."""
    v = np.asarray(values, float)
    mean = float(v.mean())
    if len(v) < 2:
        return mean, mean, mean
    half = T975.get(len(v) - 1, 1.96) * float(v.std(ddof=1)) / math.sqrt(len(v))
    return mean, max(0.0, mean - half), min(1.0, mean + half)


def summarise(runs: list[dict], out: Path) -> dict:
    """{method: {setting: {seeds: [...], ...}}} over every finished run."""
    table: dict = {}
    for run in runs:
        state, run_dir = status(out / "runs" / run["key"])
        if state != "done":
            continue
        cell = table.setdefault(run["method"], {}).setdefault(
            run["setting"], {"overrides": list(run["overrides"]), "seeds": []}
        )
        rel = str(run_dir.relative_to(out))
        cell["seeds"] += [{**s, "run": rel} for s in read_run(run_dir)]
    for settings in table.values():
        for cell in settings.values():
            cell["success"] = interval([s["success"] for s in cell["seeds"]])
    return table


def _ordering(success: dict[str, float]) -> dict | None:
    """Methods by mean success, here and in the paper, and Kendall's tau between the two
    rankings (a tie here counts as neither agreeing nor disagreeing); None below 2 methods."""
    methods = list(success)
    if len(methods) < 2:
        return None
    pairs = [(a, b) for i, a in enumerate(methods) for b in methods[i + 1 :]]
    sign = lambda x: (x > 0) - (x < 0)
    agree = sum(sign(success[a] - success[b]) * sign(PAPER[a][1] - PAPER[b][1]) for a, b in pairs)
    return {
        "ours": sorted(methods, key=lambda m: -success[m]),
        "paper": sorted(methods, key=lambda m: -PAPER[m][1]),
        "kendall_tau": agree / len(pairs),
    }


def _ranked(methods: list[str], score: dict[str, float]) -> str:
    """ "`a` > `b` = `c`": methods in order, a tie (equal score) written as one."""
    text = f"`{methods[0]}`"
    for prev, m in itertools.pairwise(methods):
        text += f" {'=' if score[m] == score[prev] else '>'} `{m}`"
    return text


def _mean_curve(seeds: list[dict], key: str) -> list[tuple[int, float]]:
    """A curve of every seed (`key`: (step, value) pairs), averaged over the seeds at each step
    any of them logged."""
    at: dict[int, list[float]] = {}
    for s in seeds:
        for step, v in s[key]:
            at.setdefault(int(step), []).append(v)
    return [(step, float(np.mean(v))) for step, v in sorted(at.items())]


def _finite(v) -> bool:
    """A logged number, not None or NaN (e.g. a rate in an epoch in which no episode ended)."""
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def _fmt(x, spec="{:.1f}", none="-"):
    return spec.format(x) if _finite(x) else none


def _mean(values):
    """The mean of the values that are :func:`_finite`, or None if none is."""
    values = [v for v in values if _finite(v)]
    return float(np.mean(values)) if values else None


def _train_success(seeds: list[dict]) -> str:
    """ "alone (helped)" training success over seeds, or "-" without training episodes (BC)."""
    alone, helped = (_mean([s[k] for s in seeds]) for k in ("train_success_alone", "train_success"))
    return "-" if helped is None else f"{_fmt(alone, '{:.1%}')} ({helped:.1%})"


def _hazards(seeds: list[dict]) -> str:
    """ "w% / f%": the held-out episodes of all seeds with an excess-wedge step and with an
    excess-force step (a run logs them whether or not the episode seats)."""
    if not all("excess_wedge" in s["hazards"] for s in seeds):
        return "-"
    episodes = sum(s["episodes"] for s in seeds)
    share = lambda k: sum(s["hazards"].get(k, 0) for s in seeds) / max(episodes, 1)
    return f"{share('excess_wedge'):.1%} / {share('excess_force'):.1%}"


def _shared(record: dict | None) -> str:
    """The report's "machine shared with" cell: method/setting of each run beside this one."""
    if record is None:
        return "not recorded"
    names = dict.fromkeys("/".join(k.split("/")[:2]) for k in record["shared_with"])
    text = ", ".join(names) or "none"
    if record.get("complete") is False:
        return f"{text} (since its resumption; before: not recorded)"
    return f"{text} (recorded afterwards)" if "recorded" in record else text


def write_report(table: dict, out: Path, args) -> str:
    """table2.md (best setting per method, then every run), table2.json; returns the markdown."""
    lines = [
        "# Table 2 on this testbed",
        "",
        f"Command: `python experiments/table2.py {' '.join(args.argv)}`; "
        f"impl={args.impl}, Stage III budget {args.env_steps:,} env steps per run "
        "(BC: demonstrations only). Success is held-out, final evaluation; mean over seeds "
        "with a 95% t-interval. Steps and minutes to 90%: the first evaluation at or above 90%, "
        "mean over the seeds that reached it (n/N); minutes compare only between runs on "
        "one card (the device each run recorded). Takeover minutes are simulated time summed "
        "over all worlds; the intervention rate is the share of steps the installer drove, "
        "mean of the last 3 epochs. Training success (the paper's Table 2 is \"computed during "
        'training"): the share of the training episodes ended in the last 3 epochs that the '
        "policy seated with no takeover, and in brackets with the installer's takeovers helping. "
        "Held-out hazards: the share of held-out episodes, seated or not, with a step of the "
        "installer's excess-wedge hazard (a loaded panel tilted inside the opening) and of its "
        "excess-force hazard (a buck surface pushed too hard; `iil_jax/installer/predicates.py`)."
        + " A run's wall minutes are its own only where no other run shared its machine: the "
        "last column of the list of every run names the runs of this driver beside it (any "
        "other work on the machine is not seen).",
        "",
        "| method | best setting | card | seeds | success (95% CI) | paper | after BC | "
        "seeds >= 90% at the end | env steps to 90% | min to 90% | takeover min | "
        "final interv. rate | training success alone (helped) | held-out hazards: wedge / "
        "force | failures (all seeds) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    best = {}
    for method in [m for m in PAPER if m in table]:
        setting, cell = max(table[method].items(), key=lambda kv: kv[1]["success"][0])
        best[method] = setting
        seeds = cell["seeds"]
        mean, lo, hi = cell["success"]
        hit = [s for s in seeds if s["steps_to_target"] is not None]
        fails: dict[str, int] = {}
        for s in seeds:
            for k, v in s["failures"].items():
                fails[k] = fails.get(k, 0) + int(v)
        ranked = sorted(fails.items(), key=lambda kv: -kv[1])
        fail_text = ", ".join(f"{k} {v}" for k, v in ranked if v)
        steps = _fmt(_mean([s["steps_to_target"] for s in hit]), "{:,.0f}")
        lines.append(
            f"| {PAPER[method][0]} (`{method}`) | {setting} | "
            f"{', '.join(sorted({s['card'] for s in seeds}))} | {len(seeds)} | "
            f"{100 * mean:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}) | {PAPER[method][1]:.1f}% | "
            f"{_fmt(_mean([s['after_bc'] for s in seeds]), '{:.1%}')} | "
            f"{sum(s['success'] >= TARGET for s in seeds)}/{len(seeds)} | "
            f"{steps} ({len(hit)}/{len(seeds)}) | "
            f"{_fmt(_mean([s['min_to_target'] for s in hit]))} | "
            f"{_fmt(_mean([s['takeover_min'] for s in seeds]))} | "
            f"{_fmt(_mean([s['final_intervention_rate'] for s in seeds]), '{:.1%}')} | "
            f"{_train_success(seeds)} | {_hazards(seeds)} | "
            f"{fail_text or 'none'} |"
        )  # fmt: skip
    means = {m: table[m][best[m]]["success"][0] for m in best}
    ordering = _ordering(means)
    if ordering is not None:
        lines += [
            "",
            f"Ordering at the best settings: {_ranked(ordering['ours'], means)}; the "
            f"paper's: {_ranked(ordering['paper'], {m: PAPER[m][1] for m in PAPER})}. "
            "Kendall's tau between the "
            f"two rankings: {ordering['kendall_tau']:+.2f} (1: the same order, -1: reversed; "
            f"{len(ordering['ours'])} methods, seed intervals not taken into account).",
        ]
    lines += [
        "",
        "## Held-out success at each evaluation",
        "",
        "Each method's best setting, mean over its seeds (env steps of Stage III).",
        "",
    ]
    for method, setting in best.items():
        curve = _mean_curve(table[method][setting]["seeds"], "curve_success")
        row = ", ".join(f"{step:,}: {100 * v:.1f}%" for step, v in curve)
        lines.append(f"- `{method}` ({setting}): {row}")
    lines += [
        "",
        "## Intervention rate, two ways",
        "",
        "Each online method's best setting, mean over its seeds: the share of steps the installer "
        "drove in each epoch (Fig. 3c), and in the episodes that ended in each epoch "
        "(Fig. 3d; in the first epochs every world is in its first seconds, so the first "
        "measure starts low). First epoch with a value, the peak, and the mean of the last 3.",
        "",
        "| method | setting | per epoch: first / peak / last 3 | ended episodes: first / peak "
        "/ last 3 |",
        "|---|---|---|---|",
    ]
    for method, setting in best.items():
        seeds = table[method][setting]["seeds"]
        cells = []
        for key in ("curve_intervention", "curve_intervention_episodes"):
            curve = _mean_curve(seeds, key)
            if not curve:
                cells.append("-")
                continue
            peak = max(curve, key=lambda c: c[1])
            cells.append(
                f"{curve[0][1]:.1%} ({curve[0][0]:,}) / {peak[1]:.1%} ({peak[0]:,}) / "
                f"{np.mean([v for _, v in curve[-3:]]):.1%}"
            )
        if cells != ["-", "-"]:
            lines.append(f"| `{method}` | {setting} | {cells[0]} | {cells[1]} |")
    lines += [
        "",
        "## Every run",
        "",
        "| method | setting | overrides | seed | success | env steps | card | wall min | run | "
        "machine shared with |",
        "|---|---|---|---:|---:|---:|---|---:|---|---|",
    ]
    for method, settings in table.items():
        for setting, cell in settings.items():
            for s in cell["seeds"]:
                sets = " ".join(cell["overrides"]) or "-"
                lines.append(
                    f"| {method} | {setting} | {sets} | {s['seed']} | {100 * s['success']:.1f}% | "
                    f"{s['env_steps']:,} | {s['card']} | {s['wall_min']:.1f} | {s['run']} | "
                    f"{_shared(s.get('sharing'))} |"
                )
    text = "\n".join(lines) + "\n"
    (out / "table2.md").write_text(text)
    report = {"best": best, "ordering": ordering, "table": table}
    (out / "table2.json").write_text(json.dumps(report, indent=1) + "\n")
    return text


def plot(table: dict, out: Path) -> Path:
    """fig3.png: held-out success, training success with no takeover and the intervention rate
    (two ways) against env steps, mean and band (min to max over seeds) of each method's best
    setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ((ax_s, ax_t), (ax_i, ax_e)) = plt.subplots(2, 2, figsize=(13, 8))
    flat = []  # (axis, mean, low, high, colour, label): one point only, e.g. BC's demos
    for i, method in enumerate(m for m in PAPER if m in table):
        colour = f"C{i}"  # one colour per method on every panel
        setting, cell = max(table[method].items(), key=lambda kv: kv[1]["success"][0])
        label = f"{PAPER[method][0]} ({setting})"
        panels = (
            (ax_s, "curve_success"),
            (ax_t, "curve_train_alone"),
            (ax_i, "curve_intervention"),
            (ax_e, "curve_intervention_episodes"),
        )
        for ax, key in panels:
            curves = [np.asarray(s[key], float) for s in cell["seeds"] if len(s[key])]
            if not curves:
                continue
            grid = np.unique(np.concatenate([c[:, 0] for c in curves]))
            ys = np.stack([np.interp(grid, c[:, 0], c[:, 1]) for c in curves])
            if len(grid) == 1:
                flat.append((ax, ys.mean(), ys.min(), ys.max(), colour, label))
                continue
            ax.plot(grid, ys.mean(0), color=colour, label=label)
            ax.fill_between(grid, ys.min(0), ys.max(0), color=colour, alpha=0.2)
    for ax, mean, low, high, colour, label in flat:  # drawn across the others' steps
        ax.axhline(mean, color=colour, linestyle="--", label=f"{label}, no Stage III")
        ax.axhspan(low, high, color=colour, alpha=0.1)
    titles = (
        (ax_s, "(a) held-out success, policy alone", "success", (-0.02, 1.02)),
        (ax_t, "(b) training episodes seated with no takeover", "share per epoch", (-0.02, 1.02)),
        (ax_i, "(c) intervention rate: steps the installer drove", "share per epoch", None),
        (ax_e, "(d) the same over the episodes ended in each epoch", "share per epoch", None),
    )
    for ax, title, ylabel, ylim in titles:
        ax.set(title=title, xlabel="env steps (Stage III)", ylabel=ylabel, ylim=ylim)
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig3.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", required=True, help="directory of the runs and the report")
    p.add_argument("--methods", default=",".join(PAPER))
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--impl", default="jax", choices=("jax", "warp"))
    p.add_argument(
        "--seeds-per-run", type=int, default=0, help="seeds one process trains (0: all of them)"
    )
    p.add_argument("--env-steps", type=int, default=500_000, help="Stage III budget per run")
    p.add_argument("--time-limit-min", type=float, default=0.0, help="per run (0: none)")
    p.add_argument(
        "--set", nargs="*", default=[], metavar="[METHOD:]KEY=VALUE", help="for every run, or "
        "for one method's runs (the sweep's own keys are set after these)"
    )  # fmt: skip
    p.add_argument("--settings", default="", help="only these settings of the sweep (names)")
    p.add_argument(
        "--jobs", type=int, default=1, help="runs trained at once, sharing the machine (on a GPU "
        "each allocates as it needs: XLA_PYTHON_CLIENT_PREALLOCATE=false unless set)"
    )  # fmt: skip
    p.add_argument("--max-runs", type=int, default=0, help="train at most this many, then report")
    p.add_argument("--report-only", action="store_true", help="train nothing")
    args = p.parse_args(argv)
    # the command that trains these runs (and resumes them); --report-only changes no figure
    args.argv = [a for a in (sys.argv[1:] if argv is None else argv) if a != "--report-only"]
    unknown = set(args.methods.split(",")) - set(PAPER)
    if unknown:
        p.error(f"--methods: unknown {', '.join(sorted(unknown))}; known: {', '.join(PAPER)}")
    try:
        args.seed_list = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds {args.seeds!r}: expected e.g. 0,1,2")
    if not args.seed_list or len(set(args.seed_list)) != len(args.seed_list):
        p.error(f"--seeds {args.seeds!r}: need distinct seeds")
    names = set(SWEEP) | {k for extra in EXTRA.values() for k in extra}
    unknown = set(args.settings.split(",")) - names - {""}
    if unknown:
        p.error(f"--settings: unknown {', '.join(sorted(unknown))}; known: {', '.join(names)}")
    if args.seeds_per_run < 0:
        p.error(f"--seeds-per-run must be >= 0, got {args.seeds_per_run}")
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.env_steps < 1:
        p.error(f"--env-steps must be >= 1, got {args.env_steps}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    out = Path(args.out).absolute()
    only = set(args.settings.split(",")) - {""}
    runs = plan(args.methods.split(","), args.seed_list, only, args.seeds_per_run)
    if not args.report_only:
        train_all(runs, out, args)
    table = summarise(runs, out)
    if not table:
        print("table2: no finished run yet")
        return 0
    print(write_report(table, out, args))
    print(f"wrote {out / 'table2.md'}, {out / 'table2.json'}, {plot(table, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
