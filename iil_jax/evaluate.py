"""`python -m iil_jax.evaluate SOURCE [--episodes N] [--video out.gif|out.mp4]`: a trained policy
on held-out episodes, with hazard events counted over every step, as a printed summary and JSON.

SOURCE is a run directory, its ``checkpoints/`` directory or one ``checkpoints/<epoch>/``, or
an export directory (``python -m iil_jax.export``, which holds the JAX agent in ``jax/``) or such
a policy directory itself (`checkpoint.save_policy`); which one is told by the files it holds.
The agent is restored (Orbax) against the config saved with it and acts alone, with no installer,
one episode per world and no auto-reset, exactly as the trainer's held-out evaluation does (same
key, same starts, same episode loop): with `--episodes` equal to the run's
`train.eval_episodes` these are the episodes of its final evaluation. A policy trained under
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
import functools
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax import checkpoint
from iil_jax import config as config_lib
from iil_jax.envs import BatchEnv, InitialCondition, scene, viewer
from iil_jax.installer import predicates
from iil_jax.training import evaluator, phases
from iil_jax.training.loop import seed_slice

PIN_FIELDS = ("pos_offset", "rot_offset_deg", "friction")
HOLD_LAST = 6  # control periods the last frame of each video episode stays on screen


# ---------------------------------------------------------------------------------- conditions
@dataclasses.dataclass(frozen=True)
class Condition:
    """Which parts of the start are pinned (None: drawn from the scene's randomisation).

    pos_offset_mm: (3,) mm, world frame; rot_offset_deg: (3,) deg rotation vector; friction: one
    Coulomb coefficient for every buck surface."""

    pos_offset_mm: tuple[float, float, float] | None = None
    rot_offset_deg: tuple[float, float, float] | None = None
    friction: float | None = None

    def validate(self, env_cfg) -> None:
        """Raises ConfigError for a start the scene cannot hold (inside the buck, mu < 0)."""
        if self.friction is not None and not (math.isfinite(self.friction) and self.friction >= 0):
            raise config_lib.ConfigError(f"--friction {self.friction!r}: need a finite mu >= 0")
        pos = np.abs(np.asarray(self.pos_offset_mm or (0.0, 0.0, 0.0))) / 1000.0
        rot = np.abs(np.asarray(self.rot_offset_deg or (0.0, 0.0, 0.0)))
        if not (np.isfinite(pos).all() and np.isfinite(rot).all()):
            raise config_lib.ConfigError("--pos-offset/--rot-offset: need finite numbers")
        # the same bound EnvConfig.validate puts on the randomisation: a start whose leading
        # corner is already inside the buck is a blown-up contact, not an episode
        pos_max = pos.max() if self.pos_offset_mm else env_cfg.pos_noise
        rot_max = rot.max() if self.rot_offset_deg else env_cfg.rot_noise_deg
        lead = 2 * scene.PANEL_HALF_WIDTH * np.sin(np.deg2rad(rot_max)) + pos_max
        if lead >= env_cfg.scene.staging_gap:
            raise config_lib.ConfigError(
                f"pinned start: the panel's leading corner would move {lead * 1000:.1f} mm "
                f"forward, beyond the {env_cfg.scene.staging_gap * 1000:.0f} mm gap to the buck "
                "at the staging pose; use smaller --pos-offset/--rot-offset"
            )

    def arrays(self) -> tuple[InitialCondition, jax.Array]:
        """(pinned values as one unbatched InitialCondition, (3,) bool mask of pinned fields)."""
        pin = InitialCondition.make(
            pos_offset=np.asarray(self.pos_offset_mm or (0.0, 0.0, 0.0)) / 1000.0,
            rot_offset_deg=self.rot_offset_deg or (0.0, 0.0, 0.0),
            friction=0.0 if self.friction is None else self.friction,
        )
        mask = jnp.asarray(
            [self.pos_offset_mm is not None, self.rot_offset_deg is not None,
             self.friction is not None]
        )  # fmt: skip
        return pin, mask

    def to_json(self) -> dict[str, Any]:
        return {
            "randomised": [
                f for f, v in zip(PIN_FIELDS, dataclasses.astuple(self), strict=True) if v is None
            ],
            **{k: v for k, v in dataclasses.asdict(self).items() if v is not None},
        }


def starts(env, key_reset: jax.Array, n: int, pin: InitialCondition, mask: jax.Array):
    """Batched InitialCondition ``[n]``: the scene's draw for each world, pinned fields replaced.

    The draw is the one `BatchEnv.reset(key_reset)` makes without `init` (world i's key is
    ``split(key_reset, n)[i]``, its condition drawn from that key's first split), so with
    nothing pinned the episodes are exactly the trainer's held-out ones."""
    keys = jax.random.split(key_reset, n)
    drawn = jax.vmap(lambda k: env.sample_initial_condition(jax.random.split(k)[0]))(keys)
    fields = [
        jnp.where(m, jnp.broadcast_to(p, d.shape), d)
        for m, p, d in zip(mask, (pin.pos_offset, pin.rot_offset_deg, pin.friction),
                           (drawn.pos_offset, drawn.rot_offset_deg, drawn.friction), strict=True)
    ]  # fmt: skip
    return InitialCondition(*fields)


# ---------------------------------------------------------------------------------- episode loop
@functools.lru_cache(maxsize=4)
def make_evaluate(cfg: config_lib.Config, n: int):
    """Jitted ``evaluate(agent, key, pin, mask) -> dict`` of ``n`` held-out episodes (cached per
    config: evaluating another checkpoint or condition of the same run compiles nothing new).

    The episode loop is the trainer's own (`training.evaluator.evaluate`, which also counts
    hazards per step); this adds the partially pinned starts: one program serves randomised and
    pinned starts (`pin`, `mask` are traced). Outputs as the trainer's, plus ``start`` (the
    episodes' InitialCondition, leaves ``[n, 3]`` / ``[n, 5]``). `cfg.train.eval_episodes`
    must be `n`."""
    p = phases.protocol(cfg)

    def evaluate(agent, key, pin, mask):
        init = starts(p.env, jax.random.split(key)[0], n, pin, mask)
        return {**evaluator.evaluate(p, agent, key, init), "start": init}

    return jax.jit(evaluate)


def seed_report(out: dict[str, Any], full_depth: float, control_dt: float) -> dict[str, Any]:
    """One seed's report (JSON-ready) from `make_evaluate`'s numpy outputs: the trainer's
    `eval/` row (`evaluator.eval_row`) with per-episode detail."""
    row = evaluator.eval_row(out, full_depth, control_dt)
    success = np.asarray(out["success"], bool)
    steps = np.asarray(out["steps"])
    modes = evaluator.failure_modes(out, full_depth)
    seat_s = steps[success] * control_dt
    start = out["start"]
    hazards = {
        k: {"steps": int(v.sum()), "episodes": int((v > 0).sum())}
        for k, v in ((k, np.asarray(out["hazard_steps"][k])) for k in predicates.HAZARDS)
    }
    any_hazard = np.any([np.asarray(out["hazard_steps"][k]) > 0 for k in predicates.HAZARDS], 0)
    return {
        "episodes": int(success.size),
        "successes": int(success.sum()),
        "success_rate": row["eval/success_rate"],
        "success_ci95": [row["eval/success_ci_low"], row["eval/success_ci_high"]],
        "failures": {m: row[f"eval/failure/{m}"] for m in evaluator.FAILURE_MODES},
        "time_to_seat_s": {
            "mean": float(seat_s.mean()) if seat_s.size else None,
            "median": float(np.median(seat_s)) if seat_s.size else None,
        },
        "hazards": hazards,
        "episodes_with_hazard": int(any_hazard.sum()),
        "final_depth_mm_mean": row["eval/final_depth_mm"],
        "final_contact_force_n_mean": row["eval/final_contact_force_n"],
        "peak_contact_force_n": {
            "mean": float(np.mean(out["peak_force"])),
            "max": float(np.max(out["peak_force"])),
        },
        "per_episode": {
            "outcome": modes.tolist(),
            "steps": steps.tolist(),
            "peak_contact_force_n": np.round(np.asarray(out["peak_force"]), 2).tolist(),
            "hazard_steps": {k: np.asarray(out["hazard_steps"][k]).tolist() for k in hazards},
            "start": {
                "pos_offset_mm": np.round(np.asarray(start.pos_offset) * 1000, 3).tolist(),
                "rot_offset_deg": np.round(np.asarray(start.rot_offset_deg), 3).tolist(),
                "friction": np.round(np.asarray(start.friction), 4).tolist(),
            },
        },
    }


# ---------------------------------------------------------------------------------- video
@functools.lru_cache(maxsize=4)
def make_video_rollout(cfg: config_lib.Config, n_total: int, k: int):
    """Jitted ``rollout(agent, key, pin, mask)``: episodes 0..k-1 of the `n_total`-episode set
    (same starts; the policy's noise is drawn anew), recorded every step for `cfg.env.horizon`
    steps by the evaluator's episode loop: qpos ``[T+1, k, nq]``, alive ``[T+1, k]`` (the frame
    belongs to the episode), depth (m) and contact force (N) ``[T+1, k]``, success ``[k]``."""
    p = phases.protocol(cfg)
    one = BatchEnv.sized(p.env, k)

    def rollout(agent, key, pin, mask):
        key_reset, key_act = jax.random.split(key)
        keys = jax.random.split(key_reset, n_total)[:k]
        init = jax.tree.map(lambda x: x[:k], starts(p.env, key_reset, n_total, pin, mask))
        state = one.reset_worlds(keys, init)
        out = evaluator.run_episodes(
            one, agent, state, key_act, p.horizon, cfg.env.horizon, cfg.installer, record=True
        )
        return {**out["frames"], "success": out["success"]}

    return jax.jit(rollout)


@functools.lru_cache(maxsize=4)
def make_drawer(cfg: config_lib.Config, size: int, chunk: int = 32):
    """``draw(qpos [F, nq]) -> {camera: uint8 [F, size, size, 3]}`` for the wrist and side
    cameras, from the JAX ray caster the pixel observations use (fixed-size chunks: one
    compile for any number of frames)."""
    from mujoco import mjx

    from iil_jax.envs import render
    from iil_jax.envs.window_insertion import CAMERAS

    env = phases.protocol(cfg).env
    renderer = render.Renderer.build(env.mj_model, CAMERAS, size, size)
    template = mjx.make_data(env.smooth_model)

    def one(qpos):
        return render.render_rgb(renderer, render.pose_data(env.smooth_model, template, qpos))[0]

    batch = jax.jit(jax.vmap(one))

    def draw(qpos: np.ndarray) -> dict[str, np.ndarray]:
        f = len(qpos)
        padded = np.concatenate([qpos, np.repeat(qpos[-1:], -f % chunk, 0)])
        parts = [jax.device_get(batch(padded[i : i + chunk])) for i in range(0, f, chunk)]
        return {cam: np.concatenate([p[cam] for p in parts])[:f] for cam in CAMERAS}

    return draw


def view_shape(size: int) -> tuple[int, int]:
    """(height, width) of the third-person view beside two stacked `size` camera views: as tall
    as the stack (with its 4-pixel separator), 4:3, even sides (H.264)."""
    height = 2 * size + 4
    return height, 2 * round(height * 2 / 3)


def compose(wrist: np.ndarray, side: np.ndarray, caption: str, view: np.ndarray | None = None):
    """One video frame with a caption bar underneath (a PIL image): wrist | side, or with a
    third-person `view` (`view_shape`), view | wrist over side."""
    from PIL import Image, ImageDraw, ImageFont

    if view is None:
        sep = np.full((wrist.shape[0], 4, 3), 255, np.uint8)
        top = np.concatenate([wrist, sep, side], axis=1)
    else:
        cams = np.concatenate([wrist, np.full((4, *wrist.shape[1:]), 255, np.uint8), side])
        sep = np.full((view.shape[0], 4, 3), 255, np.uint8)
        top = np.concatenate([view, sep, cams], axis=1)
    # the policy cameras alone keep the small bar and font; a frame people watch gets a legible
    # caption (Pillow's default font scales from Pillow 10.1 on)
    bar_h = 18 if view is None else max(18, top.shape[0] // 18)
    font = None
    if view is not None:
        try:
            font = ImageFont.load_default(size=bar_h - 8)
        except TypeError:
            font = None
    bar = np.full((bar_h, top.shape[1], 3), 24, np.uint8)
    img = Image.fromarray(np.concatenate([top, bar], axis=0))
    offset = 3 if font is None else 4
    ImageDraw.Draw(img).text((4, top.shape[0] + offset), caption, fill=(235, 235, 235), font=font)
    return img


def open_viewer(cfg: config_lib.Config, size: int) -> viewer.ThirdPersonViewer | None:
    """The third-person view for `--video`, or None (with a one-line note) where no GL context
    can be made: the video then shows the policy cameras alone."""
    mj_model, _ = scene.build(cfg.env.scene)
    try:
        return viewer.ThirdPersonViewer(mj_model, *view_shape(size))
    except viewer.ViewerUnavailable as e:
        print(f"note: video without the third-person view: {e}", file=sys.stderr)
        return None


def write_video(frames: list, path: Path, fps: float, repeats: list[int] | None = None) -> Path:
    """Writes PIL frames as GIF (Pillow) or MP4, frame i shown for ``repeats[i]`` periods of
    ``1 / fps`` (default 1); returns the path written, which is a GIF next to the requested one
    if no MP4 encoder is installed (imageio-ffmpeg or an `ffmpeg` executable)."""
    repeats = repeats or [1] * len(frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4":
        arrays = [np.asarray(f.convert("RGB")) for f, r in zip(frames, repeats, strict=True)
                  for _ in range(r)]  # fmt: skip
        h, w = arrays[0].shape[:2]
        arrays = [a[: h - h % 2, : w - w % 2] for a in arrays]  # H.264 wants even sizes
        try:
            import imageio.v2 as imageio

            with imageio.get_writer(path, fps=fps, macro_block_size=1) as writer:
                for a in arrays:
                    writer.append_data(a)
            return path
        except Exception:  # imageio or its ffmpeg plugin missing: try an ffmpeg executable
            pass
        exe = shutil.which("ffmpeg")
        if exe:
            cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                   "-s", f"{arrays[0].shape[1]}x{arrays[0].shape[0]}", "-r", str(fps),
                   "-i", "-", "-pix_fmt", "yuv420p", "-vcodec", "libx264", str(path)]  # fmt: skip
            subprocess.run(cmd, input=b"".join(a.tobytes() for a in arrays), check=True)
            return path
        gif = path.with_suffix(".gif")
        print(
            f"note: no MP4 encoder found (pip install imageio imageio-ffmpeg, or put ffmpeg on "
            f"PATH); writing {gif} instead",
            file=sys.stderr,
        )
        path = gif
    # Pillow merges identical consecutive frames, adding up their durations
    durations = [round(r * 1000 / fps) for r in repeats]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0)
    return path


def video(cfg, agent, key, condition: Condition, episodes: int, n_total: int,
          path: Path, size: int, stride: int = 1) -> dict[str, Any]:  # fmt: skip
    """Rolls out `episodes` episodes and writes them, one after the other, to `path`: every
    `stride`-th control step (and the last), each frame shown for `stride` steps (real time)."""
    rollout = make_video_rollout(cfg, n_total, min(episodes, n_total))
    rec = jax.device_get(rollout(agent, key, *condition.arrays()))
    draw = make_drawer(cfg, size)
    view = open_viewer(cfg, size)
    frames, repeats, outcomes = [], [], []
    dt = cfg.env.control_dt
    try:
        for e in range(rec["alive"].shape[1]):
            t_end = int(rec["alive"][:, e].sum())  # frames of this episode (the start included)
            seated = bool(rec["success"][e])
            outcomes.append({"episode": e, "steps": t_end - 1, "seated": seated})
            images = draw(rec["qpos"][:t_end, e])
            for t in sorted({*range(0, t_end, stride), t_end - 1}):
                caption = (
                    f"ep {e + 1}  t {t * dt:4.1f} s  depth {rec['depth'][t, e] * 1000:5.1f} mm  "
                    f"F {rec['force'][t, e]:5.0f} N  takeover off"  # the policy acts alone
                )
                if t == t_end - 1:
                    caption += "  SEATED" if seated else "  not seated"
                third = None if view is None else view(rec["qpos"][t, e])
                frames.append(compose(images["wrist"][t], images["side"][t], caption, third))
                repeats.append(min(stride, t_end - 1 - t) if t < t_end - 1 else HOLD_LAST)
    finally:
        if view is not None:
            view.close()
    written = write_video(frames, path, 1.0 / dt, repeats)
    return {
        "path": str(written),
        "episodes": outcomes,
        "frames": len(frames),
        "duration_s": sum(repeats) * dt,
        "size": size,
        "stride": stride,
        "third_person": view is not None,
    }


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
        meta = checkpoint.read_meta(source, step)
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
    condition: Condition = Condition(),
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
    full_depth = phases.protocol(cfg).full_depth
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
    out.write_text(json.dumps(result, indent=1))
    print_report(result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
