"""The training entry point: config validation, and a tiny end-to-end run of the protocol."""

from __future__ import annotations

import json
import math

import pytest

from iil_jax import config as config_lib
from iil_jax import train

TINY = [
    "train.num_demos=2",
    "train.bc_steps=30",
    "train.warmup_steps=20",
    "train.online_steps=20",
    "train.steps_per_epoch=10",
    "train.updates_per_epoch=5",
    "train.buffer_capacity=400",
    "train.eval_episodes=2",
    "env.num_envs=2",
    "env.horizon=40",
    "agent.actor_hidden_dims=[32,32]",
    "agent.critic_hidden_dims=[32,32]",
    "agent.batch_size=16",
]


@pytest.mark.parametrize(
    "override, key",
    [
        ("env.num_envs=many", "env.num_envs"),
        ("agent.alpah=3", "agent.alpah"),
        ("train.method=ppo", "train.method"),
        ("env.impl=cuda", "env.impl"),
        ("installer.stall_window=-1", "installer.stall_window"),
        ("agent.horizon=0", "agent.horizon"),
        ("train.warmup_steps=-5", "train.warmup_steps"),
        ("nonsense=1", "nonsense"),
    ],
)
def test_bad_configs_are_rejected_naming_the_key(override, key):
    with pytest.raises(config_lib.ConfigError, match=key.replace(".", r"\.")):
        config_lib.load_config(None, [override])


def test_every_method_config_loads():
    for method in config_lib.METHODS:
        cfg = config_lib.load_config(f"configs/{method}.yaml")
        assert cfg.train.method == method
    assert config_lib.load_config("configs/fql_h1.yaml").agent.horizon == 1
    cfg = config_lib.load_config(train.DEFAULT_CONFIG, ["agent.alpha=30", "env.num_envs=8"])
    assert cfg.agent.alpha == 30.0 and cfg.env.num_envs == 8


def test_main_rejects_a_bad_config_before_compiling(capsys):
    assert train.main(["--set", "env.horizon=0", "--no-compile-cache"]) == 2
    assert "env.horizon" in capsys.readouterr().err


@pytest.mark.slow  # ~5 min on 2 CPU cores: it compiles five MJX programs
def test_tiny_end_to_end_run_writes_every_output(tmp_path):
    """The full method (QC-FQL + interventions) through all three stages on a tiny config."""
    code = train.main(["--no-compile-cache", "--set", *TINY, f"train.run_dir={tmp_path}"])
    assert code == 0
    (run_dir,) = list(tmp_path.iterdir())
    for name in ("config.yaml", "metrics.jsonl", "metrics.csv", "curves.png", "final_eval.json"):
        assert (run_dir / name).is_file(), name
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    stages = {r["stage"] for r in rows}
    assert {"demos", "bc", "after_bc", "warmup", "online", "final"} <= stages
    # Stage II takes no gradient step: the counter stays at the BC stage's
    for r in rows:
        if r["stage"] == "warmup":
            assert r["train/gradient_steps"] == 30
    online = [r for r in rows if r["stage"] == "online"]
    # Stage III: ceil(20 env steps / (2 worlds x 10 steps)) = 1 epoch of 5 updates
    assert len(online) == 1 and online[-1]["train/gradient_steps"] == 30 + 5
    for r in rows:
        for k, v in r.items():
            if isinstance(v, float) and k not in ("train/success_rate", "eval/time_to_seat_s"):
                assert math.isfinite(v), (k, r["stage"])
    final = json.loads((run_dir / "final_eval.json").read_text())
    assert 0.0 <= final["eval/success_rate"] <= 1.0
    assert any(k.startswith("critic/") for k in online[-1])
    assert any(k.startswith("installer/") for k in online[-1])
