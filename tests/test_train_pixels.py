"""The pixel path end to end: the full method from the two cameras, through every stage."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from iil_jax import checkpoint
from iil_jax import config as config_lib
from iil_jax.data import replay
from iil_jax.envs.config import IMAGE_SHAPE
from tests.test_train import assert_rows_finite, run_main

BC_STEPS, UPDATES = 4, 2
TINY_PIXELS = [
    "train.num_demos=2",
    f"train.bc_steps={BC_STEPS}",
    "train.warmup_steps=20",
    "train.online_steps=20",
    "train.steps_per_epoch=10",
    f"train.updates_per_epoch={UPDATES}",
    "train.buffer_capacity=200",
    "train.eval_episodes=2",
    "train.time_limit_min=0",
    "env.num_envs=2",
    "env.horizon=20",
    "agent.actor_hidden_dims=[16,16]",
    "agent.critic_hidden_dims=[16,16]",
    "agent.flow_steps=2",
    "agent.batch_size=4",
    "agent.encoder.stem_width=8",
    "agent.encoder.stage_widths=[8,8,8,8]",
    "agent.encoder.norm_groups=2",
    "agent.encoder.spatial_features=2",
    "agent.encoder.bottleneck_dim=16",
    "agent.encoder.fusion_dims=[16]",
]


def test_pixel_config_loads_and_its_buffer_fits_an_h100():
    cfg = config_lib.load_config("configs/qc_fql_pixels.yaml")
    assert cfg.train.method == "qc_fql" and cfg.env.obs_mode == "pixels"
    assert cfg.agent.horizon == 10 and cfg.agent.augment_pad == 4
    b = cfg.env.num_envs
    obs = {
        "proprio": jnp.zeros((b, 18)),
        "wrist": jnp.zeros((b, *IMAGE_SHAPE), jnp.uint8),
        "side": jnp.zeros((b, *IMAGE_SHAPE), jnp.uint8),
    }
    no = jnp.zeros(b, bool)
    example = replay.transition(obs, jnp.zeros((b, 7)), jnp.zeros(b), no, no, no, obs)
    # shapes only: nothing is allocated
    buffer = jax.eval_shape(lambda: replay.init(example, cfg.train.buffer_capacity))
    size = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(buffer))
    per_transition = size / cfg.train.buffer_capacity
    assert 96 * 1024 < per_transition < 100 * 1024  # one frame per step, ~3% of final frames
    # the collection program holds the old and the new buffer: twice this must leave room
    assert 2 * size < 42e9, size


@pytest.mark.parametrize("card, minutes", [("h100", 8), ("h200", 14)])
def test_the_pixel_config_is_the_one_its_headline_runs_measured(card, minutes):
    """RESULTS.md's pixel figures for the config (H100: 92.2% at 9.2 min; H200: 95.3% at
    10.3 min) ran `configs/qc_fql_pixels.yaml` with `env.impl=warp` and a time limit: every key
    each run recorded must still resolve to its value, or the figure no longer describes the
    config (keys added since are not in the record)."""
    import dataclasses

    import yaml

    run = Path(f"experiments/results/train_qc_fql_pixels_f32_warp_{card}_config.yaml")
    recorded = yaml.safe_load(run.read_text())
    cfg = config_lib.load_config(
        "configs/qc_fql_pixels.yaml", ["env.impl=warp", f"train.time_limit_min={minutes}"]
    )

    def differing(saved, now, at=""):
        if isinstance(saved, dict):
            return [d for k, v in saved.items() for d in differing(v, now[k], f"{at}.{k}")]
        same = list(saved) == list(now) if isinstance(saved, list) else saved == now
        return [] if same else [(at, saved, now)]

    assert differing(recorded, dataclasses.asdict(cfg)) == []


@pytest.mark.slow  # ~21 min on 2 shared CPU cores: MJX and the ray caster in every program
def test_tiny_pixel_run_of_the_full_method_writes_every_output(tmp_path):
    """configs/qc_fql_pixels.yaml shrunk: uint8 cameras into the buffer, random crops and the
    ResNet encoders in BC and online updates, the pixel policy acting and evaluated."""
    run_dir = run_main("configs/qc_fql_pixels.yaml", TINY_PIXELS, tmp_path)
    saved = checkpoint.read_meta(run_dir)["config"]
    assert saved["env"]["obs_mode"] == "pixels" and saved["agent"]["augment_pad"] == 4
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert {"demos", "bc", "after_bc", "warmup", "online", "final"} <= {r["stage"] for r in rows}
    assert_rows_finite(rows)
    (online,) = [r for r in rows if r["stage"] == "online"]
    assert online["train/gradient_steps"] == BC_STEPS + UPDATES
    assert math.isfinite(online["critic/loss"]) and math.isfinite(online["actor/flow_loss"])
    final = json.loads((run_dir / "final_eval.json").read_text())
    assert final["eval/episodes"] == 2 and 0.0 <= final["eval/success_rate"] <= 1.0


def test_seed_sweeps_keep_culling_as_their_worlds_render_as_one_batch():
    """A sweep's physics and images are the folded batch of all its seeds' worlds, rendered
    outside the seed vmap, so the renderer's batch-wide cull decision stays a real branch."""
    from iil_jax.envs.wrappers import SeedFoldedEnv
    from iil_jax.training import loop

    cfg = config_lib.load_config("configs/qc_fql_pixels.yaml", ["env.num_envs=2"])
    p = loop.compile_phases(cfg, 2).protocol
    assert any(ids.size for ids in p.env.renderer.culled)
    assert isinstance(p.batch_env, SeedFoldedEnv) and p.batch_env.num_envs == 2
    assert p.batch_env.folded.num_envs == 4 and p.batch_env.folded.env.renderer is not None
