"""`python -m iil_jax.train`: the three-stage installer-in-the-loop protocol (paper Sec. 3.2).

    Stage I    the scripted installer demonstrates; the agent is behaviour-cloned on the demos
    Stage II   non-updating warm-up: the agent acts, the online buffer fills, no gradient step
    Stage III  online learning with control sharing, 50/50 offline/online batches

This module is the command line. The phases are pure functions of one training state
(`iil_jax.training.phases`), each one jitted program (`iil_jax.training.loop.compile_phases`);
the loop (`loop.run`) only logs, evaluates and checkpoints between them. With several seeds
every phase is vmapped over a leading seed axis of the whole training state.

    python -m iil_jax.train                                # small CPU default (configs/default)
    python -m iil_jax.train --config configs/qc_fql.yaml --set env.num_envs=4096
    python -m iil_jax.train --seeds 0,1,2,3,4              # five seeds in one program
    python -m iil_jax.train --resume runs/qc_fql-seed0-... # continue from the last checkpoint
    python -m iil_jax.train ... --walltime-min 50          # checkpoint and exit (a job limit)

Several hosts: the same command on each, with ``--set mesh.devices=0`` and the environment of
`iil_jax.sharding.initialize_distributed` (or inside a Slurm / Open MPI job of one task per host);
the run directory must be on a file system every host sees.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
import yaml

from iil_jax import checkpoint, resources, sharding
from iil_jax import config as config_lib
from iil_jax.outputs import RunLogger, machine
from iil_jax.training import loop

DEFAULT_CONFIG = resources.config_path("default")  # packaged: found from any directory


EXIT_RESUME = 3  # exit status of a run stopped by --walltime-min (continue with --resume)


def parse_seeds(text: str | None) -> tuple[int, ...] | None:
    """'0,1,2' or '0-4' -> (0, 1, 2) / (0, 1, 2, 3, 4)."""
    if text is None:
        return None
    try:
        if "-" in text and "," not in text:
            lo, hi = (int(v) for v in text.split("-"))
            seeds = tuple(range(lo, hi + 1))
        else:
            seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as e:
        raise config_lib.ConfigError(f"--seeds {text!r}: expected e.g. 0,1,2 or 0-4") from e
    if not seeds or len(set(seeds)) != len(seeds):
        raise config_lib.ConfigError(f"--seeds {text!r}: need distinct seeds")
    return seeds


def parser() -> argparse.ArgumentParser:
    """The command line of `python -m iil_jax.train`."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--config",
        default=None,
        help="YAML config file, or a packaged config's name "
        f"({', '.join(resources.config_names())}; default: default)",
    )
    p.add_argument(
        "--set",
        nargs="*",
        action="extend",  # a repeated --set adds to the earlier ones
        default=[],
        metavar="KEY=VALUE",
        help="overrides, e.g. --set agent.alpha=30 env.num_envs=4096",
    )
    p.add_argument("--seeds", default=None, help="train several seeds at once, e.g. 0,1,2 or 0-4")
    p.add_argument(
        "--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint"
    )
    p.add_argument(
        "--walltime-min",
        type=float,
        default=0.0,
        metavar="MIN",
        help="checkpoint and exit with status 3 after the first epoch past MIN minutes of this "
        "process (a job time limit); continue with --resume",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in ~/.cache/iil_jax or $JAX_COMPILATION_CACHE_DIR "
        "(re-runs start faster)",
    )
    return p


def physics_line(impl: str) -> str:
    """The log line that says which physics backend and device a run uses, and what else the
    machine offers (Warp needs warp-lang and an NVIDIA GPU)."""
    from mujoco.mjx import warp as mjx_warp  # mjx's own record of whether Warp loaded

    device = jax.devices()[0]
    on = "cpu" if device.platform == "cpu" else f"{device.platform} ({device.device_kind})"
    nvidia = device.platform == "gpu" and "nvidia" in device.device_kind.lower()
    warp_loads = bool(mjx_warp.WARP_INSTALLED) and mjx_warp.mujoco_warp is not None
    line = f"physics: impl={impl} on {on}"
    if impl == "warp":
        if nvidia:
            return line
        return f"{line} (MuJoCo Warp is meant for NVIDIA GPUs; env.impl=jax runs anywhere)"
    if nvidia and warp_loads:
        return f"{line} (--set env.impl=warp is several times faster on this GPU)"
    if nvidia:
        return f"{line} (install .[warp] for impl=warp, several times faster on this GPU)"
    if warp_loads:
        return f"{line} (impl=warp needs an NVIDIA GPU)"
    return f"{line} (install .[warp] and use an NVIDIA GPU for impl=warp)"


def main(argv: list[str] | None = None) -> int:
    t_start = time.perf_counter()
    p = parser()
    args = p.parse_args(argv)
    if args.walltime_min < 0:
        p.error(f"--walltime-min must be >= 0, got {args.walltime_min}")
    try:
        sharding.initialize_distributed()  # several hosts: before anything touches a device
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    primary = sharding.is_primary()
    if not args.no_compile_cache:
        # MJX programs take tens of seconds to compile on CPU; the persistent cache makes a
        # second run with the same shapes start in seconds (JAX_COMPILATION_CACHE_DIR moves it)
        if not jax.config.jax_compilation_cache_dir:
            jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache/iil_jax/xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    try:
        if args.resume:
            # where the arrays live may change (a checkpoint restores onto any device count)
            if args.config or args.seeds or any(not s.startswith("mesh.") for s in args.set):
                raise config_lib.ConfigError(
                    "--resume continues a run with its saved config and seeds; drop --config, "
                    "--seeds and every --set but mesh.*"
                )
            # the run directory, also when given its checkpoints/ or one step's directory
            root, step = checkpoint.locate(args.resume)
            run_dir = root.parent
            meta = checkpoint.read_meta(run_dir)
            if step is not None and step != meta["epoch"]:
                raise config_lib.ConfigError(
                    f"--resume {args.resume}: a run resumes from its last checkpoint "
                    f"({meta['epoch']}), not checkpoint {step}; give the run directory {run_dir}"
                )
            overrides = config_lib.parse_overrides(args.set)
            cfg = config_lib.build_config(config_lib.merge(meta["config"], overrides))
            seeds = tuple(meta["seeds"])
        else:
            config = resources.config_path(args.config) if args.config else DEFAULT_CONFIG
            if not config.is_file():
                raise config_lib.ConfigError(
                    f"--config {args.config}: no such file, nor a packaged config "
                    f"({', '.join(resources.config_names())})"
                )
            cfg = config_lib.load_config(config, args.set)
            seeds = parse_seeds(args.seeds) or (cfg.train.seed,)
            if len(seeds) > 1:
                loop.compile_phases(cfg, len(seeds))  # rejects what a sweep cannot run, first
        loop.recorded_demos(cfg)  # a recorded demo set that cannot be used, before any output
        if cfg.train.tensorboard and importlib.util.find_spec("tensorboardX") is None:
            raise config_lib.ConfigError(
                "train.tensorboard=true needs tensorboardX: pip install -e '.[tb]'"
            )
    except (config_lib.ConfigError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not args.resume:
        # every process of a multi-host run names the same directory: process 0's clock
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(sharding.agreed(int(time.time()))))
        tag = f"seed{seeds[0]}" if len(seeds) == 1 else f"seeds{seeds[0]}-{seeds[-1]}"
        run_dir = Path(cfg.train.run_dir) / f"{cfg.train.method}-{tag}-{stamp}"
        run_dir.mkdir(parents=True, exist_ok=True)
        if primary:
            (run_dir / "config.yaml").write_text(
                yaml.safe_dump(config_lib.to_dict(cfg), sort_keys=False)
            )
    logger = RunLogger(
        run_dir, resume=bool(args.resume), tensorboard=cfg.train.tensorboard, primary=primary
    )
    logger.console(
        f"run dir: {run_dir}  |  method {cfg.train.method}  |  seeds {list(seeds)}  |  "
        f"{cfg.env.num_envs} worlds on {jax.default_backend()}"
    )
    logger.console(physics_line(cfg.env.impl))
    try:
        walltime_s = 60 * args.walltime_min - (time.perf_counter() - t_start)
        finals = loop.run(
            cfg,
            logger,
            seeds,
            resume=bool(args.resume),
            walltime_s=max(walltime_s, 1e-9) if args.walltime_min else 0.0,
        )
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        logger.close()
    if finals is None:  # stopped at --walltime-min, checkpointed: resume needed
        return EXIT_RESUME
    if not primary:
        return 0
    summary = {"seeds": list(seeds), "per_seed": finals, "machine": machine()}
    if len(finals) > 1:
        rates = np.array([f["eval/success_rate"] for f in finals])
        summary["eval/success_rate_mean"] = float(rates.mean())
        summary["eval/success_rate_std"] = float(rates.std(ddof=1))
    (run_dir / "final_eval.json").write_text(json.dumps({**finals[0], **summary}, indent=1))
    for seed, final in zip(seeds, finals, strict=True):
        logger.console(
            f"seed {seed}: final held-out success {final['eval/success_rate']:.1%} "
            f"(95% CI {final['eval/success_ci_low']:.1%}-{final['eval/success_ci_high']:.1%}, "
            f"{final['eval/episodes']} episodes)"
        )
    logger.console(f"outputs in {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
