"""Judges the installer's takeover predicates by their consequences (fork and roll).

For each pilot, one watch-only rollout of `--episodes` worlds (one episode each, up to
`--steps` control steps): wherever a predicate fires, the rest of that unaided episode is the
fork's branch (`iil_jax.installer.judge`). A firing is *necessary* if the branch then meets a
hazard (excess force, excess wedge, suction lost) or never seats (jam, stall, timeout, drop),
*unnecessary* if it seats cleanly. Reported per predicate and for any of them: firings
(onsets), precision (necessary / fired) and recall (of the failed episodes, the share with a
firing at or before the failure), for every installer setting in `--settings`, replayed over
the same recorded cues. With `--sharing`, each pilot is also run as the policy under control
sharing with each setting, for its takeover (intervention) rate.

Pilots: `demonstrator` (the scripted expert with the human aim of Stage I), `expert` (perfect
aim), `noisy` or `noisy:SIGMA` (the demonstrator with N(0, SIGMA^2) action noise, 0.3 by
default: a stand-in for an imperfect learned policy), `push` (a straight push), or
`run:RUN_DIR` (a trained checkpoint's agent, executing its chunks as in training; a policy or
export directory works too; `run:RUN_DIR@K` for the K-th seed of a sweep).

Examples:
  python experiments/eval_predicates.py --episodes 64 --steps 300          # CPU, ~30 min
  python experiments/eval_predicates.py --impl warp --episodes 1024 --steps 600 \\
      --pilots demonstrator,expert,noisy,run:runs/qc_fql-... --sharing --out preds.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np
import yaml

from iil_jax import checkpoint, evaluate
from iil_jax import config as config_lib
from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv
from iil_jax.installer import judge, perception
from iil_jax.installer import predicates as P
from iil_jax.installer.config import HUMAN_AIM, InstallerConfig
from iil_jax.installer.expert import Installer
from iil_jax.installer.sharing import ControlSharing
from iil_jax.training.loop import seed_slice

# Installer settings compared, as overrides of InstallerConfig: "before" is the calibration the
# predicates had before they were judged by their consequences; "default" is today's.
BEFORE = {
    "misfit_tolerance": 0.0003,
    "approach_speed": 0.0,
    "lookahead_s": 0.0,
    "idle_window": 0,
    "funnel_slope": 2.0,
    "stall_window": 10,
    "stall_progress": 0.002,
    "wedge_alarm_force": 40.0,
    "wedge_angle_deg": 1.5,
    "max_reinsertions": 3,
}
SETTINGS = {"before": BEFORE, "default": {}}


def make_pilot(name: str, env: WindowInsertionEnv) -> tuple[judge.Pilot, dict]:
    """(pilot, description) for a pilot name (see the module docstring)."""
    if name.startswith("run:"):
        # a run directory (or one of its checkpoints), or a policy / export directory; one seed
        # of a sweep as run:RUN_DIR@K, K its index in the sweep
        source, at, index = name[4:].rpartition("@")
        if not (at and index.isdigit()):
            source, index = name[4:], None
        try:
            cfg, agent, seeds, _ = evaluate.restore_source(
                source, seed_index=None if index is None else int(index)
            )
        except (config_lib.ConfigError, checkpoint.CheckpointError) as e:  # missing, corrupt, bad K
            raise SystemExit(f"{name}: {e}") from None
        if index is None and len(seeds) > 1:
            raise SystemExit(f"{name}: a sweep of seeds {seeds}; name one as "
                             f"run:{source}@K, K from 0 to {len(seeds) - 1}")  # fmt: skip
        i = int(index or 0)
        agent = seed_slice(agent, i, len(seeds))
        if cfg.env.obs_mode != env.cfg.obs_mode:
            raise SystemExit(f"{name}: trained on obs_mode={cfg.env.obs_mode}, env has "
                             f"{env.cfg.obs_mode}; pass --obs-mode {cfg.env.obs_mode}")  # fmt: skip
        desc = {"method": cfg.train.method, "seed": seeds[i]}
        return judge.agent_pilot(agent, cfg.agent.horizon), desc
    human = dataclasses.replace(InstallerConfig(), **HUMAN_AIM)
    if name == "demonstrator":
        return judge.expert_pilot(Installer.make(env, human)), {"aim": HUMAN_AIM}
    if name == "expert":
        return judge.expert_pilot(Installer.make(env)), {"aim": "perfect"}
    if name.split(":")[0] == "noisy":  # noisy or noisy:SIGMA
        sigma = float(name.split(":")[1]) if ":" in name else 0.3
        return judge.expert_pilot(Installer.make(env, human), sigma), {"action_noise": sigma}
    if name == "push":
        return judge.push_pilot(), {"push": 0.4}
    raise SystemExit(f"unknown pilot {name!r}")


def _file(pilot: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in pilot)


def save_rollout(path: Path, rec: dict) -> None:
    """The parts of an unaided rollout that judging needs, as one .npz."""
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {
        f"cues.{f.name}": getattr(rec["cues"], f.name) for f in dataclasses.fields(perception.Cues)
    }
    flat.update({f"hazard_kind.{k}": v for k, v in rec["hazard_kind"].items()})
    for k in ("live", "seated", "steps", "hazard", "max_contact_force"):
        flat[k] = rec[k]
    np.savez_compressed(path, **flat)


def load_rollout(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"{path}: no saved rollout (run with --save-rollouts first)")
    z = dict(np.load(path))
    rec = {k: z[k] for k in ("live", "seated", "steps", "hazard", "max_contact_force")}
    rec["cues"] = perception.Cues(
        **{f.name: z[f"cues.{f.name}"] for f in dataclasses.fields(perception.Cues)}
    )
    rec["hazard_kind"] = {
        k.split(".", 1)[1]: v for k, v in z.items() if k.startswith("hazard_kind.")
    }
    return rec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--pilots", default="demonstrator,expert,noisy")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--steps", type=int, default=300, help="control steps per unaided branch")
    p.add_argument("--impl", default="jax")
    p.add_argument("--obs-mode", default=EnvConfig().obs_mode)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--settings", default=",".join(SETTINGS), help="names in SETTINGS")
    p.add_argument(
        "--try",
        dest="tries",
        action="append",
        default=[],
        metavar="NAME:KEY=V,KEY=V",
        help="an extra setting: InstallerConfig overrides on top of the default",
    )
    p.add_argument("--sharing", action="store_true", help="also measure takeover rates")
    p.add_argument("--sharing-steps", type=int, default=300)
    p.add_argument(
        "--sharing-settings", default=None, help="settings measured under sharing (default: all)"
    )
    p.add_argument("--out", default=None, help="JSON file for the full results")
    p.add_argument(
        "--save-rollouts",
        default=None,
        metavar="DIR",
        help="also save each pilot's recorded rollout (cues, hazards) as DIR/<pilot>.npz",
    )
    p.add_argument(
        "--load-rollouts",
        default=None,
        metavar="DIR",
        help="judge rollouts saved by --save-rollouts instead of rolling (no physics)",
    )
    args = p.parse_args()
    # rollouts compile for minutes on CPU; a re-run with the same shapes reuses them
    jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache/iil_jax/xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)

    env = WindowInsertionEnv(
        EnvConfig(impl=args.impl, obs_mode=args.obs_mode, num_envs=args.episodes)
    )
    benv = BatchEnv(env)
    settings = {name: SETTINGS[name] for name in args.settings.split(",") if name}
    for text in args.tries:
        name, _, pairs = text.partition(":")
        settings[name] = {
            k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in pairs.split(",") if kv)
        }
    watchers = {
        name: judge.with_overrides(InstallerConfig(), over) for name, over in settings.items()
    }
    geom = Installer.make(env).geom
    hazard_installer = Installer.make(env)  # hazard thresholds are the same in every setting
    results = {
        "config": {**vars(args), "backend": jax.default_backend()},
        "settings": {k: dataclasses.asdict(v) for k, v in watchers.items()},
        "pilots": {},
    }
    key = jax.random.key(args.seed)
    for pilot_name in args.pilots.split(","):
        pilot, desc = make_pilot(pilot_name, env)
        key_reset, key_roll, key_share = jax.random.split(jax.random.fold_in(key, 0), 3)
        t0 = time.perf_counter()
        saved = Path(args.load_rollouts or args.save_rollouts or ".") / f"{_file(pilot_name)}.npz"
        if args.load_rollouts:
            rec = load_rollout(saved)
        else:
            roll = jax.jit(
                lambda k1, k2, pilot=pilot: judge.unaided_rollout(
                    hazard_installer, benv, pilot, benv.reset(k1), k2, args.steps
                )
            )
            rec = jax.device_get(roll(key_reset, key_roll))
            if args.save_rollouts:
                save_rollout(saved, rec)
        entry = {
            "description": desc,
            "rollout_s": time.perf_counter() - t0,
            "outcomes": judge.outcome_counts(rec),
            "median_steps": float(np.median(rec["steps"])),
            "by_setting": {},
        }
        for name, watch in watchers.items():
            fired = jax.device_get(
                jax.jit(lambda c, live, w=watch: judge.replay_predicates(w, geom, c, live))(
                    rec["cues"], rec["live"]
                )
            )
            row = {"judged": judge.judge(fired, rec["hazard"], rec["live"], rec["seated"])}
            shared_settings = (args.sharing_settings or ",".join(settings)).split(",")
            if args.sharing and name in shared_settings:
                sharing = ControlSharing(Installer.make(env, watch), benv)
                t1 = time.perf_counter()
                shared_run = jax.jit(
                    lambda k, s=sharing, pilot=pilot: judge.shared_rollout(
                        s, pilot, k, args.sharing_steps
                    )
                )
                shared = jax.device_get(shared_run(key_share))
                done = shared["done"]
                row["sharing"] = {
                    "intervention_rate": float(shared["intervened"].mean()),
                    "takeovers": int(shared["takeover_start"].sum()),
                    "episodes": int(done.sum()),
                    "episodes_seated": int(shared["success"].sum()),
                    "episodes_with_takeover": int(((shared["episode_takeovers"] > 0) & done).sum()),
                    "hazard_steps": int(shared["hazard"].sum()),
                    "triggers": {k: int(shared[f"trigger/{k}"].sum()) for k in P.PREDICATES},
                    "seconds": time.perf_counter() - t1,
                }  # fmt: skip
            entry["by_setting"][name] = row
        results["pilots"][pilot_name] = entry
        print(f"\n== {pilot_name} ({entry['outcomes']}, {entry['rollout_s']:.0f} s)")
        header = f"{'setting':<10} {'predicate':<22} {'fired':>6} {'prec':>6} {'recall':>6}"
        print(header + ("   takeover rate" if args.sharing else ""))
        for name, row in entry["by_setting"].items():
            for pred, j in row["judged"].items():
                extra = ""
                if "sharing" in row and pred == "any":
                    extra = f"   {row['sharing']['intervention_rate']:.2%}"
                print(f"{name:<10} {pred:<22} {j['fired']:>6} {j['precision']:>6.2f} "
                      f"{j['recall']:>6.2f}{extra}")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
