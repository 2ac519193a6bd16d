"""Videos of a policy's held-out episodes: a third-person view of the arm, panel and buck
(MuJoCo's renderer, `envs.viewer`) beside the policy's wrist and side cameras, captioned with
time, depth and force; `python -m iil_jax.evaluate --video` writes them. The episodes are rolled
by the evaluator's one episode loop (`training.evaluator.run_episodes`, recording every step)."""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from iil_jax import config as config_lib
from iil_jax.envs import BatchEnv, scene, viewer
from iil_jax.training import evaluator, phases
from iil_jax.training.evaluator import Condition, starts

HOLD_LAST = 6  # control periods the last frame of each video episode stays on screen


@functools.lru_cache(maxsize=4)
def make_video_rollout(cfg: config_lib.Config, n_total: int, k: int):
    """Jitted ``rollout(agent, key, pin, mask)``: episodes 0..k-1 of the `n_total`-episode set
    (same starts; the policy's noise is drawn anew), recorded every step for `cfg.env.horizon`
    steps by the evaluator's episode loop: qpos ``[T+1, k, nq]``, alive ``[T+1, k]`` (the frame
    belongs to the episode), depth (m) and contact force (N) ``[T+1, k]``, success ``[k]``."""
    p = phases.protocol(cfg, split_worlds=False)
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
    from iil_jax.envs.config import CAMERAS

    env = phases.protocol(cfg, split_worlds=False).env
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
