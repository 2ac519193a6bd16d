"""Rendering throughput of the JAX ray caster against batch size: both cameras at 128x128.

For each batch size B it times, after compilation, one jitted program that takes (B, nq) qpos,
recomputes kinematics (`render.pose_data`) and renders every camera of every world, as
`obs_mode='pixels'` does at each control step. Rates: worlds/s (both cameras) and frames/s
(= cameras x worlds/s). The qpos are reset states of the env (random starts), so each camera sees
what it sees in training. `--physics` also times one control step of `BatchEnv.step` in state
mode at the same batch, the yardstick of the issue's aim (rendering cheaper than one step), and
`--pixel-step` one control step in pixels mode (physics, one batch render, terminal frames).

`--cull off` renders every geom for every camera; `on` uses the env's per-camera fast sets
(`WindowInsertionEnv.build_renderer`; exact, see render.py) with one decision per batch, as the
env does under vmap; `both` times the two in one process. `full_used` reports that decision.

Examples:
  python experiments/bench_render.py --batch 1,4,16                                   # CPU
  python experiments/bench_render.py --impl warp --batch 1024,4096,16384 --physics    # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

# run as a script from experiments/, so the sibling benchmark is importable
from bench_env import median_time

from iil_jax.envs import BatchEnv, EnvConfig, WindowInsertionEnv, render
from iil_jax.envs.wrappers import resolve_batch_mode


def _start_qpos(env: WindowInsertionEnv, batch: int) -> jax.Array:
    """(batch, nq) random starts; one world's reset is mapped, which compiles it once."""
    keys = jax.random.split(jax.random.key(0), batch)
    return jax.jit(lambda k: jax.lax.map(lambda kk: env.reset(kk).data.qpos, k))(keys)


def bench_render(env, renderer, qpos, batch_mode: str, repeats: int) -> dict:
    def pose(q):
        return render.pose_data(env.smooth_model, env._template, q)

    def batched(f):
        return jax.jit(jax.vmap(f) if batch_mode == "vmap" else (lambda q: jax.lax.map(f, q)))

    if batch_mode == "vmap":  # as the env renders a vmapped batch: one culling decision
        fn = jax.jit(lambda q: render.render_batch(renderer, jax.vmap(pose)(q)))
    else:
        fn = batched(lambda q: render.render_rgb(renderer, pose(q)))
    t0 = time.perf_counter()
    _, full = jax.block_until_ready(fn(qpos))
    compile_s = time.perf_counter() - t0
    seconds = median_time(fn, qpos, repeats=repeats)
    kinematics_s = median_time(batched(lambda q: pose(q).geom_xpos), qpos, repeats=repeats)
    batch, ncam = qpos.shape[0], len(renderer.cameras)
    return {
        "worlds": batch,
        "cameras": list(renderer.cameras),
        "batch_mode": batch_mode,
        "fast_set_geoms": [int(sum(c.ids.size for c in cs)) for cs in renderer.fast_classes],
        # vmap: the batch's one decision (0 or 1); map: the share of worlds drawn in full
        "full_used": float(np.mean(np.asarray(full))),
        "seconds_per_call": seconds,
        "worlds_per_s": batch / seconds,
        "frames_per_s": batch * ncam / seconds,
        "compile_s": compile_s,
        "kinematics_s": kinematics_s,  # of seconds_per_call: recomputing poses from qpos
    }


def bench_warp_renderer(env, renderer, qpos, repeats: int) -> dict:
    """MJX's Warp batch renderer (NVIDIA GPU only) on the same poses: its time per call (BVH
    refit + both cameras, RGB, depth and segmentation) and how often its per-pixel geom id
    equals the ray caster's, to judge whether it could replace it on a GPU."""
    from mujoco import mjx

    batch = qpos.shape[0]
    wenv = WindowInsertionEnv(dataclasses.replace(env.cfg, impl="warp", num_envs=batch))
    mx = wenv.step_model
    data = jax.jit(jax.vmap(lambda q: mjx.forward(mx, wenv._step_template.replace(qpos=q))))(qpos)
    rc = mjx.create_render_context(
        mjm=env.mj_model,
        nworld=batch,
        cam_res=(renderer.width, renderer.height),
        render_rgb=True,
        render_depth=True,
        render_seg=True,
        use_textures=True,
        use_shadows=False,
        enabled_geom_groups=[0, 1, 2],
        cam_active=list(renderer.cameras),
    )
    ctx = rc.pytree()

    @jax.jit
    def fn(d):
        d = mjx.refit_bvh(mx, d, ctx)
        rgb, depth, seg, _ = mjx.render_with_segmentation(mx, d, ctx)
        return rgb, depth, seg

    t0 = time.perf_counter()
    rgb, depth, seg = jax.block_until_ready(fn(data))
    compile_s = time.perf_counter() - t0
    seconds = median_time(fn, data, repeats=repeats)
    ours = jax.jit(
        jax.vmap(
            lambda q: {
                c: render.render(renderer, render.pose_data(env.smooth_model, env._template, q), c)
                for c in renderer.cameras
            }
        )
    )(qpos)
    agree = {}
    for k, name in enumerate(renderer.cameras):  # outputs are indexed in cam_active's order
        ids = np.asarray(mjx.get_segmentation(ctx, k, seg))  # (B, H, W)
        frame = ours[name]
        # depth along the view ray (or along the optical axis; both are reported), ours > 0
        warp_depth = np.asarray(mjx.get_depth(ctx, k, depth, 100.0))[..., 0] * 100.0
        dist = np.asarray(frame.dist)
        axial = dist * (-renderer.ray_dirs_cam[k, :, 2]).reshape(renderer.height, renderer.width)
        hit = (dist > 0) & (ids == np.asarray(frame.opaque_id))
        agree[name] = {
            "geom_id_equal": float(np.mean(ids == np.asarray(frame.geom_id))),
            "opaque_id_equal": float(np.mean(ids == np.asarray(frame.opaque_id))),
            "depth_median_abs_diff_ray": float(np.median(np.abs(warp_depth - dist)[hit])),
            "depth_median_abs_diff_axial": float(np.median(np.abs(warp_depth - axial)[hit])),
            "rgb_mean_abs_diff": float(
                np.mean(
                    np.abs(
                        np.asarray(mjx.get_rgb(ctx, k, rgb)) * 255.0
                        - np.asarray(frame.rgb, np.float32)
                    )
                )
            ),
        }
    return {
        "worlds": batch,
        "seconds_per_call": seconds,
        "frames_per_s": batch * len(renderer.cameras) / seconds,
        "compile_s": compile_s,
        "agreement_with_ray_caster": agree,
    }


def bench_physics(
    impl: str, batch: int, batch_mode: str, repeats: int, obs_mode: str = "state"
) -> dict:
    env = WindowInsertionEnv(
        EnvConfig(impl=impl, batch_mode=batch_mode, num_envs=batch, obs_mode=obs_mode)
    )
    benv = BatchEnv(env)
    state = jax.jit(benv.reset)(jax.random.key(0))
    action = jnp.zeros((batch, 7)).at[:, 0].set(0.3).at[:, 6].set(1.0)
    step = jax.jit(benv.step)
    seconds = median_time(step, state, action, repeats=repeats)
    return {"worlds": batch, "control_step_s": seconds, "control_steps_per_s": batch / seconds}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--impl", default="jax", help="physics impl of the env (rendering is JAX)")
    p.add_argument("--batch", default="1,4,16", help="comma-separated world counts")
    p.add_argument("--batch-mode", default="vmap", help="vmap or map (over worlds), or auto")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", type=int, default=128, help="image height = width (pixels)")
    p.add_argument("--groups", default="0,1,2", help="rendered geom groups (2 = the arm)")
    p.add_argument("--physics", action="store_true", help="also time one BatchEnv control step")
    p.add_argument(
        "--pixel-step", action="store_true", help="also time one pixels-mode BatchEnv step"
    )
    p.add_argument("--cull", default="on", choices=["on", "off", "both"], help="see above")
    p.add_argument(
        "--warp-renderer", action="store_true", help="also time MJX's Warp renderer (GPU only)"
    )
    p.add_argument("--out", default="", help="also write the summary JSON here")
    args = p.parse_args()

    env = WindowInsertionEnv(EnvConfig(impl=args.impl))
    groups = tuple(int(g) for g in args.groups.split(","))
    renderers = {}
    if args.cull in ("off", "both"):
        renderers["off"] = render.Renderer.build(
            env.mj_model, ("wrist", "side"), args.size, args.size, geom_groups=groups
        )
    if args.cull in ("on", "both"):
        if groups != (0, 1, 2) or args.size != 128:
            p.error("--cull on uses the env's renderer: default --groups and --size only")
        renderers["on"] = env.build_renderer()
    renderer = next(iter(renderers.values()))
    batch_mode = resolve_batch_mode(args.batch_mode)
    results = []
    for batch in (int(b) for b in args.batch.split(",")):
        qpos = _start_qpos(env, batch)
        row = {"worlds": batch}
        for cull, r in renderers.items():
            row[f"cull_{cull}"] = bench_render(env, r, qpos, batch_mode, args.repeats)
        mode = resolve_batch_mode("auto")
        if args.physics:
            phys = bench_physics(args.impl, batch, mode, args.repeats)
            row["physics"] = phys
            for cull in renderers:
                timed = row[f"cull_{cull}"]
                timed["render_over_physics"] = timed["seconds_per_call"] / phys["control_step_s"]
        if args.pixel_step:
            row["pixel_step"] = bench_physics(args.impl, batch, mode, args.repeats, "pixels")
            if args.physics:
                pix, phys = row["pixel_step"]["control_step_s"], row["physics"]["control_step_s"]
                row["pixel_step"]["over_state_step"] = pix / phys
        if args.warp_renderer:
            try:
                row["warp_renderer"] = bench_warp_renderer(env, renderer, qpos, args.repeats)
            except Exception as e:  # a failed probe is a result: reported, not raised
                row["warp_renderer"] = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(row), flush=True)
        results.append(row)
    summary = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "image": [args.size, args.size, 3],
        "geom_groups": list(groups),
        "rendered_geoms": int(sum(c.ids.size for c in renderer.classes)),
        "cull": args.cull,
        "results": results,
    }
    print(json.dumps(summary, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
