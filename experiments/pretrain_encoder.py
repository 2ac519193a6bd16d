"""Pretrains the pixel encoder on this project's own rendered frames (an encoder to start from).

The paper's ResNet-10 (as HIL-SERL's) starts from ImageNet weights, which these machines cannot
fetch; trained from scratch with 20 demonstrations, the pixel policy seats 0.8% after BC
against 32.9% from state. This script gives the encoder something to start from. The scripted
demonstrator, with action noise so that the panel also visits the poses a learning policy puts
it in, drives `--worlds` pixel worlds for `--steps` control steps; every `--every`-th step's
cameras and proprio are kept with what a vision system would estimate from them: the panel's
pose error to the opening (the `state` mode's pose features, without their noise), its slip on
the suction cup and its rotation relative to the flange (from the privileged vector, which the
policy never sees). The agent's own encoder (`agent.encoder` of `--config`: ResNet-10, spatial
embeddings, fusion with proprio) with a linear head regresses these standardised targets under
the learners' random crop; the last `--holdout` share of the worlds is held out for R^2 per
target. The encoder's weights go to `--out` (msgpack; a run loads them with
`agent.encoder.init_from=FILE`), its description (targets, R^2, data, machine) beside it.

Usage::

    python experiments/pretrain_encoder.py --impl warp --worlds 256 --steps 600 --every 4 \\
        --train-steps 3000 --store-dtype bfloat16 --out assets/encoders/resnet10_pose.msgpack
    python experiments/pretrain_encoder.py --worlds 2 --steps 8 --every 2 --train-steps 4 \\
        --batch 4 --set agent.encoder.stage_widths=[8] --out enc_smoke.msgpack   # CPU smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from iil_jax import config as config_lib
from iil_jax import outputs
from iil_jax.agents.networks import (
    COMPUTE_DTYPES,
    EncoderConfig,
    ObsEncoder,
    augment_observations,
    save_encoder,
)
from iil_jax.envs import BatchEnv, WindowInsertionEnv
from iil_jax.installer import judge
from iil_jax.installer.config import HUMAN_AIM
from iil_jax.installer.expert import Installer

# the regression targets, as slices of the privileged vector (`WindowInsertionEnv._observe`)
TARGETS = {"pose_error": slice(18, 24), "slip": slice(30, 33), "panel_in_flange": slice(33, 36)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--config", default="configs/qc_fql_pixels.yaml", help="env and encoder")
    p.add_argument("--set", nargs="*", default=[], help="KEY=VALUE overrides of --config")
    p.add_argument("--impl", default="jax", help="physics backend: jax or warp")
    p.add_argument("--worlds", type=int, default=256)
    p.add_argument("--steps", type=int, default=600, help="control steps per world")
    p.add_argument("--every", type=int, default=4, help="keep every K-th step's frames")
    p.add_argument("--noise", type=float, default=0.3, help="demonstrator action noise sigma")
    p.add_argument("--train-steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--holdout", type=float, default=0.125, help="share of worlds held out")
    p.add_argument(
        "--log-every",
        type=int,
        default=250,
        help="steps per jitted call and line (the total rounds up to a multiple)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="encoder file to write (msgpack)")
    p.add_argument(
        "--store-dtype",
        default="float32",
        choices=sorted(COMPUTE_DTYPES),
        help="dtype of the weights in the file (bfloat16: half the size, to ship it)",
    )
    args = p.parse_args(argv)
    if args.every < 1 or args.steps < args.every or args.worlds < 2:
        p.error("need --every >= 1, --steps >= --every and --worlds >= 2")
    return args


class Regressor(nn.Module):
    """The agent's observation encoder under a linear head: obs -> ``[N, out_dim]``."""

    encoder: EncoderConfig
    out_dim: int

    @nn.compact
    def __call__(self, obs: dict) -> jax.Array:
        return nn.Dense(self.out_dim)(ObsEncoder(self.encoder, name="obs_encoder")(obs))


def collect(benv: BatchEnv, pilot: judge.Pilot, key: jax.Array, steps: int, every: int):
    """Frames under `pilot`: (obs with leaves ``[K, B, ...]``, targets ``[K, B, T]``), K =
    steps // every, recording only the kept steps (a 128x128 pair is 96 KiB per world)."""
    key_reset, key_init, key_loop = jax.random.split(key, 3)
    state = benv.reset(key_reset)
    carry = (state, pilot.init(key_init, state))

    def step(carry, key):
        state, memory = carry
        key_act, key_restart = jax.random.split(key)
        action, memory = pilot.act(memory, state, key_act)
        state = benv.step(state, action)
        return (state, pilot.restart(memory, state, state.done > 0, key_restart)), None

    def kept(carry, key):
        carry, _ = jax.lax.scan(step, carry, jax.random.split(key, every))
        state = carry[0]
        privileged = state.info["privileged"]
        targets = jnp.concatenate([privileged[:, s] for s in TARGETS.values()], axis=-1)
        return carry, (state.obs, targets)

    _, (obs, targets) = jax.lax.scan(kept, carry, jax.random.split(key_loop, steps // every))
    return obs, targets


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    cfg = config_lib.load_config(args.config, args.set)
    _, encoder = config_lib.encoder_of(cfg)
    encoder = dataclasses.replace(encoder, init_from="", shared=False, freeze_backbone=False)
    env_cfg = dataclasses.replace(
        cfg.env, impl=args.impl, num_envs=args.worlds, obs_mode="pixels"
    )  # fmt: skip
    env = WindowInsertionEnv(env_cfg)
    human = dataclasses.replace(cfg.installer, **HUMAN_AIM)
    pilot = judge.expert_pilot(Installer.make(env, human), args.noise)
    key_data, key_init, key_train = jax.random.split(jax.random.key(args.seed), 3)

    t0 = time.perf_counter()
    benv = BatchEnv(env)
    obs, targets = jax.jit(lambda key: collect(benv, pilot, key, args.steps, args.every))(key_data)
    jax.block_until_ready(targets)
    t_collect = time.perf_counter() - t0
    # held out by world: frames of one episode are alike, so a split by frame would flatter
    held = round(args.holdout * args.worlds) or 1
    train_part = lambda x: x[:, :-held].reshape(-1, *x.shape[2:])  # [K * B_train, ...]
    test_part = lambda x: x[:, -held:].reshape(-1, *x.shape[2:])
    obs_train, obs_test = jax.tree.map(train_part, obs), jax.tree.map(test_part, obs)
    y_train, y_test = train_part(targets), test_part(targets)
    del obs
    mean, std = y_train.mean(0), y_train.std(0) + 1e-6
    n_train = y_train.shape[0]
    print(f"{n_train} training and {y_test.shape[0]} held-out frames in {t_collect:.1f} s "
          f"({args.worlds} worlds x {args.steps // args.every} kept steps)")  # fmt: skip

    model = Regressor(encoder, y_train.shape[-1])
    params = model.init(key_init, jax.tree.map(lambda x: x[:1], obs_train))["params"]
    tx = optax.adam(args.lr)
    opt_state = tx.init(params)
    pad = (
        cfg.agent.policy.augment_pad if cfg.method["agent"] == "flow_bc" else cfg.agent.augment_pad
    )

    def loss_fn(params, batch_obs, batch_y):
        pred = model.apply({"params": params}, batch_obs)
        return jnp.mean(jnp.square(pred - (batch_y - mean) / std))

    # the frames are arguments, not closures: a closure would bake gigabytes into the program
    @jax.jit
    def train(params, opt_state, key, obs_train, y_train):
        def one(carry, key):
            params, opt_state = carry
            key_idx, key_aug = jax.random.split(key)
            idx = jax.random.randint(key_idx, (args.batch,), 0, n_train)
            batch_obs = jax.tree.map(lambda x: x[idx], obs_train)
            batch_obs = augment_observations(key_aug, batch_obs, encoder.image_keys, pad)
            loss, grads = jax.value_and_grad(loss_fn)(params, batch_obs, y_train[idx])
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        steps = min(args.log_every, args.train_steps)
        (params, opt_state), losses = jax.lax.scan(
            one, (params, opt_state), jax.random.split(key, steps)
        )
        return params, opt_state, losses.mean()

    chunk = min(64, y_test.shape[0])

    @jax.jit
    def predict(params, obs):
        # in chunks: a whole held-out set through the ResNet at once would not fit
        chunks = jax.tree.map(lambda x: x.reshape(-1, chunk, *x.shape[1:]), obs)
        out = jax.lax.map(lambda o: model.apply({"params": params}, o), chunks)
        return out.reshape(-1, out.shape[-1]) * std + mean

    def r2(params) -> dict[str, float]:
        n = (y_test.shape[0] // chunk) * chunk
        pred = predict(params, jax.tree.map(lambda x: x[:n], obs_test))
        err = np.asarray(jnp.sum(jnp.square(pred - y_test[:n]), 0))
        var = np.asarray(jnp.sum(jnp.square(y_test[:n] - y_test[:n].mean(0)), 0)) + 1e-12
        out, i = {}, 0
        for name, s in TARGETS.items():
            width = s.stop - s.start
            out[name] = float(1.0 - err[i : i + width].sum() / var[i : i + width].sum())
            i += width
        return out

    t0, done, history = time.perf_counter(), 0, []
    while done < args.train_steps:
        key_train, key = jax.random.split(key_train)
        params, opt_state, loss = train(params, opt_state, key, obs_train, y_train)
        done += min(args.log_every, args.train_steps)
        history.append({"step": done, "loss": float(loss), "s": time.perf_counter() - t0})
        print(f"step {done:>6}  loss {float(loss):.4f}  {history[-1]['s']:.0f} s", flush=True)
    scores = r2(params)
    print("held-out R^2: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
    meta = {
        "encoder": dataclasses.asdict(encoder),
        "targets": {k: [s.start, s.stop] for k, s in TARGETS.items()},
        "held_out_r2": scores,
        "frames": {"train": n_train, "held_out": int(y_test.shape[0])},
        "collect_s": t_collect,
        "history": history,
        "args": vars(args),
        "machine": outputs.machine(),
    }
    save_encoder(args.out, params["obs_encoder"], meta, args.store_dtype)
    print(f"wrote {args.out} (load it with agent.encoder.init_from={args.out})")
    return meta


if __name__ == "__main__":
    main()
