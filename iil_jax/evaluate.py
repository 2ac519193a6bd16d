"""`python -m iil_jax.evaluate SOURCE [--episodes N] [--video out.gif|out.mp4]`: a trained policy
on held-out episodes, with hazard events counted over every step, as a printed summary and JSON.

SOURCE is a run directory, its ``checkpoints/`` directory or one ``checkpoints/<epoch>/``, or
an export directory (``python -m iil_jax.export``, which holds the JAX agent in ``jax/``) or such
a policy directory itself (`checkpoint.save_policy`); which one is told by the files it holds.
The agent is restored (Orbax) against the config saved with it and acts alone, with no installer,
one episode per world and no auto-reset, exactly as the trainer's held-out evaluation does (same
key, same starts, same episode loop): with `--episodes` equal to the run's
`train.eval_episodes` these are the episodes of its evaluations, the first round of its final
one (`train.final_eval_rounds`). A policy trained under
`env.impl=warp` is evaluated under `impl=jax` on a machine without a GPU, which it says (the
backends agree, experiments/RESULTS.md). On top of that this loop counts, at every step of every
episode:

    excess_force    a buck surface pushed beyond `installer.damage_force` (300 N by default)
    excess_wedge    inside the opening, loaded beyond `installer.wedge_force` and tilted beyond
                    `installer.damage_wedge_deg`
    suction_lost    the cup held the panel before the step and does not after it

(`installer.predicates.hazards`, the same events the control-sharing metrics log). A hazard's
`steps` is the number of control steps on which it held, `episodes` the number of episodes in
which it held at least once. The peak contact force of each episode is reported as well.

Starts follow the scene's randomisation; `--pos-offset`, `--rot-offset` and `--friction` pin
their part of it (the rest stays random), e.g. `--rot-offset 0,0,3` for a 3 deg yaw at every
start with random position and friction. A seed sweep evaluates every seed on the same episodes
(or one, `--seed-index`). `--video` rolls out `--video-episodes` further episodes of the policy
(the first starts of the same set) and writes a third-person view of the arm, panel and buck
(MuJoCo's renderer, `envs.viewer`) beside the policy's wrist and side cameras, captioned with
time, depth, force and whether the installer has taken over; without a GL backend (EGL or
OSMesa) it says so and shows the policy cameras alone. GIF with Pillow, MP4 with imageio-ffmpeg
or an `ffmpeg` executable; without an encoder it says so and writes a GIF.

    python -m iil_jax.evaluate runs/qc_fql-seed0-... --episodes 200
    python -m iil_jax.evaluate runs/qc_fql-seed0-... --friction 0.8 --video rollout.gif
    python -m iil_jax.evaluate policy_dir --episodes 16 --video seat.gif

Exit status 2 with the reason for a missing, partial, corrupt or mismatched checkpoint or
policy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from iil_jax import checkpoint, outputs, video
from iil_jax import config as config_lib
from iil_jax.training import phases
from iil_jax.training.evaluator import Condition, make_evaluate, seed_report
from iil_jax.training.loop import seed_slice


# ---------------------------------------------------------------------------------- driver
def _triple(text: str, flag: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise config_lib.ConfigError(f"{flag} {text!r}: expected three numbers, e.g. 0,1.5,0")
    return values  # type: ignore[return-value]


def _step_of(source: Path, step: int | None) -> int | None:
    """A `checkpoints/<epoch>/` source names its step (else the latest would be taken)."""
    if step is None and source.parent.name == checkpoint.CHECKPOINT_DIR and source.name.isdigit():
        return int(source.name)
    return step


def restore_source(
    source: str | Path, step: int | None = None, seed_index: int | None = None
) -> tuple[config_lib.Config, Any, list[int], dict[str, Any]]:
    """(saved config, agent, seeds, provenance) of a run directory (any of its forms) or a
    policy directory (an export directory or its ``jax/``).

    Provenance: ``kind`` ('run' or 'policy'), ``checkpoint_step`` and ``env_steps`` (None where
    a policy does not record them). Raises CheckpointError or ConfigError (arguments)."""
    source = Path(source)
    policy = checkpoint.policy_dir(source)
    if policy is not None:
        if step is not None:
            raise config_lib.ConfigError(
                f"--checkpoint-step {step}: {source} is an exported policy, which holds one agent"
            )
        meta = checkpoint.read_policy_meta(policy)
        seed = meta.get("seed")
        seeds = [seed if seed is not None else meta.get("config", {}).get("train", {}).get("seed")]
    else:
        step = _step_of(source, step)
        meta = checkpoint.read_meta(source, step, agent_only=True)
        seeds = list(meta.get("seeds", [0]))
    if seed_index is not None and not 0 <= seed_index < len(seeds):
        raise config_lib.ConfigError(
            f"--seed-index {seed_index}: the {'policy' if policy else 'checkpoint'} holds "
            f"{len(seeds)} seed(s) {seeds}"
        )
    if policy is not None:
        cfg, agent = checkpoint.load_policy(policy)
        info = {"kind": "policy", "checkpoint_step": meta.get("epoch"),
                "env_steps": meta.get("env_steps"), "run": meta.get("run")}  # fmt: skip
    else:
        cfg, agent = checkpoint.restore_agent(source, step)
        info = {"kind": "run", "checkpoint_step": int(meta["epoch"]),
                "env_steps": int(meta.get("env_steps", 0))}  # fmt: skip
    return cfg, agent, seeds, info


def runnable_impl(cfg: config_lib.Config) -> tuple[config_lib.Config, str | None]:
    """`cfg`, under impl=jax if it says warp and this machine has no GPU, with a one-line
    note saying so (else None)."""
    if cfg.env.impl != "warp" or jax.default_backend() != "cpu":
        return cfg, None
    note = (
        "note: trained with env.impl=warp; this machine has no GPU, so it is evaluated with "
        "impl=jax (the two agree on seating and jamming, experiments/RESULTS.md 'Backend "
        "agreement')"
    )
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, impl="jax")), note


def evaluate_checkpoint(
    source: str | Path,
    episodes: int,
    condition: Condition | None = None,
    seed_index: int | None = None,
    step: int | None = None,
    video_path: str | Path | None = None,
    video_episodes: int = 2,
    video_size: int = 256,
    video_stride: int = 1,
) -> dict[str, Any]:
    """Restores `source` (a run or a policy directory), evaluates it and returns the report
    (see the module docstring).

    Raises CheckpointError (checkpoint or policy) or ConfigError (arguments)."""
    condition = condition or Condition()
    source = Path(source)
    if episodes < 1:
        raise config_lib.ConfigError(f"--episodes {episodes}: need at least one")
    saved_cfg, agent, seeds, info = restore_source(source, step, seed_index)
    condition.validate(saved_cfg.env)
    saved_cfg, impl_note = runnable_impl(saved_cfg)
    if impl_note:
        print(impl_note, file=sys.stderr)
    cfg = dataclasses.replace(
        saved_cfg, train=dataclasses.replace(saved_cfg.train, eval_episodes=episodes)
    )
    full_depth = phases.protocol(cfg, split_worlds=False).full_depth
    key = jax.random.key(cfg.train.eval_seed)
    run = make_evaluate(cfg, episodes)
    pin, mask = condition.arrays()
    chosen = range(len(seeds)) if seed_index is None else [seed_index]
    per_seed = []
    for i in chosen:
        t0 = time.perf_counter()
        out = jax.device_get(run(seed_slice(agent, i, len(seeds)), key, pin, mask))
        report = {"seed": seeds[i], **seed_report(out, full_depth, cfg.env.control_dt)}
        report["eval_s"] = time.perf_counter() - t0
        per_seed.append(report)
    result: dict[str, Any] = {
        "source": str(source),
        "source_kind": info["kind"],
        "checkpoint_step": info["checkpoint_step"],
        "env_steps": info["env_steps"],
        "method": cfg.train.method,
        "obs_mode": cfg.env.obs_mode,
        "impl": cfg.env.impl,
        "episodes": episodes,
        "eval_seed": cfg.train.eval_seed,
        "condition": condition.to_json(),
        "hazard_thresholds": {
            "damage_force_n": cfg.installer.damage_force,
            "wedge_force_n": cfg.installer.wedge_force,
            "damage_wedge_deg": cfg.installer.damage_wedge_deg,
        },
        "seeds": [r["seed"] for r in per_seed],
        "per_seed": per_seed,
    }
    if impl_note:
        result["impl_note"] = impl_note.removeprefix("note: ")
    if info.get("run"):
        result["run"] = info["run"]
    if len(per_seed) > 1:
        rates = np.array([r["success_rate"] for r in per_seed])
        result["success_rate_mean"] = float(rates.mean())
        result["success_rate_std"] = float(rates.std(ddof=1))
    if video_path is not None:
        i = chosen[0]
        result["video"] = video(
            cfg, seed_slice(agent, i, len(seeds)), key, condition, video_episodes,
            episodes, Path(video_path), video_size, video_stride,
        )  # fmt: skip
        result["video"]["seed"] = seeds[i]
    return result


def _fmt_s(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} s"


def print_report(result: dict[str, Any]) -> None:
    cond = result["condition"]
    pinned = {k: v for k, v in cond.items() if k != "randomised"}
    step, env_steps = result["checkpoint_step"], result["env_steps"]
    if result.get("source_kind") == "policy":
        origin = f"exported policy {result['source']}"
        if step is not None:
            origin += f" (checkpoint {step} of {result.get('run') or 'its run'}"
            origin += f", {env_steps:,d} env steps)" if env_steps is not None else ")"
    else:
        origin = f"checkpoint {step} ({env_steps:,d} env steps)"
    print(
        f"{result['method']} {origin}, {result['episodes']} held-out episodes, "
        f"starts {'pinned ' + json.dumps(pinned) if pinned else 'randomised'}"
    )
    for r in result["per_seed"]:
        lo, hi = r["success_ci95"]
        fails = ", ".join(f"{m} {c}" for m, c in r["failures"].items() if c) or "none"
        hz = ", ".join(
            f"{k} {v['steps']} steps in {v['episodes']} episodes" for k, v in r["hazards"].items()
        )
        print(
            f"seed {r['seed']}: success {r['success_rate']:.1%} "
            f"({r['successes']}/{r['episodes']}, 95% CI {lo:.1%}-{hi:.1%})\n"
            f"  failures: {fails}\n"
            f"  time to seat: mean {_fmt_s(r['time_to_seat_s']['mean'])}, "
            f"median {_fmt_s(r['time_to_seat_s']['median'])}\n"
            f"  hazards: {hz} ({r['episodes_with_hazard']} episodes with any); peak contact "
            f"force mean {r['peak_contact_force_n']['mean']:.0f} N, "
            f"max {r['peak_contact_force_n']['max']:.0f} N"
        )
    if "success_rate_mean" in result:
        print(
            f"over {len(result['per_seed'])} seeds: success {result['success_rate_mean']:.1%} "
            f"+- {result['success_rate_std']:.1%} (std)"
        )
    if "video" in result:
        print(f"video: {result['video']['path']} ({result['video']['frames']} frames)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m iil_jax.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "source",
        help="run directory, its checkpoints/ or one checkpoints/<epoch>/, or an export directory",
    )
    p.add_argument("--episodes", type=int, default=200, help="held-out episodes (default 200)")
    p.add_argument("--checkpoint-step", type=int, default=None, help="default: the latest")
    p.add_argument("--seed-index", type=int, default=None, help="one seed of a sweep")
    # argparse reads "-3,0,0" as an option: negative triples take "=", e.g. --rot-offset=-3,0,0
    p.add_argument(
        "--pos-offset",
        default=None,
        metavar="X,Y,Z",
        help="pin the offset (mm); --pos-offset=-1,0,0",
    )
    p.add_argument(
        "--rot-offset",
        default=None,
        metavar="X,Y,Z",
        help="pin the rotation (deg); --rot-offset=-3,0,0",
    )
    p.add_argument("--friction", type=float, default=None, help="pin mu on every buck surface")
    p.add_argument(
        "--out", default=None, help="JSON (default: eval_<time>.json in the run or export dir)"
    )
    p.add_argument("--video", default=None, help="also write a rollout video (.gif or .mp4)")
    p.add_argument("--video-episodes", type=int, default=2, help="episodes in the video")
    p.add_argument("--video-size", type=int, default=256, help="pixels per camera view")
    p.add_argument(
        "--video-stride", type=int, default=1, help="draw every k-th control step (smaller files)"
    )
    p.add_argument("--no-compile-cache", action="store_true", help="do not use ~/.cache/iil_jax")
    args = p.parse_args(argv)
    if not args.no_compile_cache:  # as in `iil_jax.train`: a second evaluation starts in seconds
        jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache/iil_jax/xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        condition = Condition(
            pos_offset_mm=args.pos_offset and _triple(args.pos_offset, "--pos-offset"),
            rot_offset_deg=args.rot_offset and _triple(args.rot_offset, "--rot-offset"),
            friction=args.friction,
        )
        if args.video_episodes < 1 or args.video_size < 8 or args.video_stride < 1:
            raise config_lib.ConfigError(
                "--video-episodes >= 1, --video-size >= 8 and --video-stride >= 1 needed"
            )
        result = evaluate_checkpoint(
            args.source, args.episodes, condition, args.seed_index, args.checkpoint_step,
            args.video, args.video_episodes, args.video_size, args.video_stride,
        )  # fmt: skip
    except (checkpoint.CheckpointError, config_lib.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if result["source_kind"] == "policy":  # beside policy.json, not inside the agent's jax/
        home = checkpoint.policy_dir(args.source)
        home = home.parent if home.name == checkpoint.EXPORT_JAX_DIR else home
    else:
        home = checkpoint.checkpoint_root(args.source).parent
    out = Path(args.out) if args.out else home / f"eval_{time.strftime('%Y%m%d-%H%M%S')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**result, "machine": outputs.machine()}, indent=1))
    print_report(result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
