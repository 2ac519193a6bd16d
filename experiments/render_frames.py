"""Writes what the policy sees: wrist and side camera frames as PNG, and a rollout as a GIF.

Rolls out one world of the `obs_mode='pixels'` env from a pinned start with a scripted push
along the insertion axis (suction on), and saves its observations, i.e. exactly the 128x128
uint8 images the policy receives:
  <out>/wrist_<k>.png, <out>/side_<k>.png   native 128x128 frames at a few steps k
  <out>/pair_<k>.png                       wrist | side side by side, scaled up for viewing
  <out>/rollout.gif                        every step, wrist | side

Needs Pillow (a dependency of matplotlib) for PNG and GIF. On CPU the first step compiles for a
few minutes.

Example:
  python experiments/render_frames.py --out experiments/frames --steps 12 --rot-offset 0,0,1.5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from iil_jax.envs import EnvConfig, InitialCondition, WindowInsertionEnv

try:
    from PIL import Image
except ImportError as err:  # pragma: no cover - depends on the installation
    raise SystemExit(
        "render_frames.py needs Pillow to write PNG/GIF (pip install pillow); mujoco has no image "
        "writer"
    ) from err


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def rollout(env: WindowInsertionEnv, init: InitialCondition, steps: int, push: float):
    """Observations (steps + 1 dicts of numpy uint8 images) and the success flag per step."""
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    state = reset(jax.random.key(0), init)
    action = jnp.zeros(7).at[0].set(push).at[6].set(1.0)
    frames, success = [jax.tree.map(np.asarray, state.obs)], [0.0]
    for _ in range(steps):
        state = step(state, action)
        frames.append(jax.tree.map(np.asarray, state.obs))
        success.append(float(state.info["success"]))
        if float(state.done):
            break
    return frames, success


def pair(obs: dict, scale: int) -> Image.Image:
    """wrist | side, with a 2-pixel separator, upscaled by `scale` (nearest: pixels stay pixels)."""
    sep = np.full((obs["wrist"].shape[0], 2, 3), 255, np.uint8)
    img = Image.fromarray(np.concatenate([obs["wrist"], sep, obs["side"]], axis=1))
    return img.resize((img.width * scale, img.height * scale), Image.NEAREST)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="experiments/frames")
    p.add_argument("--steps", type=int, default=12, help="control steps (10 Hz)")
    p.add_argument("--push", type=float, default=0.6, help="action along the insertion axis")
    p.add_argument("--pos-offset", default="0,0,0", help="start offset from staging (m, world)")
    p.add_argument("--rot-offset", default="0,0,0", help="start rotation vector (deg, world)")
    p.add_argument("--keyframes", default="0,mid,last", help="steps saved as PNG")
    p.add_argument("--scale", type=int, default=2, help="upscaling of pair_*.png")
    p.add_argument("--gif-scale", type=int, default=1, help="upscaling of the GIF")
    args = p.parse_args()

    env = WindowInsertionEnv(EnvConfig(obs_mode="pixels"))
    init = InitialCondition.make(_floats(args.pos_offset), _floats(args.rot_offset))
    frames, success = rollout(env, init, args.steps, args.push)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    last = len(frames) - 1
    names = {"0": 0, "mid": last // 2, "last": last}
    for key in args.keyframes.split(","):
        k = names[key] if key in names else int(key)
        for cam in ("wrist", "side"):
            Image.fromarray(frames[k][cam]).save(out / f"{cam}_{k:03d}.png", optimize=True)
        pair(frames[k], args.scale).save(out / f"pair_{k:03d}.png", optimize=True)
    gif = [pair(f, args.gif_scale) for f in frames]
    gif[0].save(out / "rollout.gif", save_all=True, append_images=gif[1:], duration=100, loop=0)
    print(f"{len(frames)} frames (seated: {max(success) > 0}) written to {out}")


if __name__ == "__main__":
    main()
