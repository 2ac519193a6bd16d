"""The Table 2 driver (`experiments/table2.py`): its plan, and resuming where it stopped."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from . import _experiments

table2 = _experiments.load("table2")
_FILE = Path(table2.__file__)

TINY = [
    "train.num_demos=2",
    "train.bc_steps=30",
    "train.warmup_steps=14",
    "train.steps_per_epoch=10",
    "train.buffer_capacity=400",
    "train.eval_episodes=2",
    "train.eval_every=1",
    "env.num_envs=2",
    "env.horizon=40",
    "qc_fql:agent.actor_hidden_dims=[32,32]",  # the agents' configs differ: one method's keys
    "qc_fql:agent.critic_hidden_dims=[32,32]",
    "qc_fql:agent.batch_size=16",
    "bc:agent.policy.actor_hidden_dims=[32,32]",
    "bc:agent.policy.batch_size=16",
]


def test_every_method_gets_the_same_sweep_and_bc_its_demonstrations_only():
    runs = table2.plan(list(table2.PAPER), [0, 1], per_run=1)
    by = {}
    for r in runs:
        by.setdefault(r["method"], set()).add(r["setting"])
        assert len(r["seeds"]) == 1  # --seeds-per-run 1: one process per seed
    for method in ("qc_fql", "qc_fql_no_interv", "fql_h1"):
        assert by[method] == set(table2.SWEEP)
    assert by["hil_serl"] == set(table2.SWEEP) | set(table2.EXTRA["hil_serl"])
    assert by["bc"] == {"demos"}
    assert len({r["key"] for r in runs}) == len(runs)
    # by default a setting's seeds are one process; --settings keeps BC's one setting
    folded = table2.plan(["bc", "qc_fql"], [0, 1, 2], {"utd200"})
    assert [(r["setting"], r["seeds"]) for r in folded] == [
        ("demos", (0, 1, 2)),
        ("utd200", (0, 1, 2)),
    ]
    pairs = table2.plan(["bc"], [0, 1, 2], per_run=2)
    assert [r["seeds"] for r in pairs] == [(0, 1), (2,)]


def test_a_run_gets_the_shared_its_methods_and_its_settings_overrides_in_that_order(tmp_path):
    args = table2.parse(["--out", "x", "--set", "env.num_envs=8", "bc:agent.policy.horizon=5",
                         "qc_fql:train.updates_per_epoch=7", "--env-steps", "40"])  # fmt: skip
    bc, ours = table2.plan(["bc", "qc_fql"], [0], {"utd2000"})
    sets = lambda run: table2.command(run, tmp_path, args)[8:]  # what follows --set
    assert "agent.policy.horizon=5" in sets(bc) and "train.online_steps=40" not in sets(bc)
    assert "train.updates_per_epoch=7" not in sets(bc)
    theirs = sets(ours)
    assert "env.num_envs=8" in theirs and "train.online_steps=40" in theirs
    assert theirs[-1] == "train.updates_per_epoch=2000"  # the sweep's key wins over --set
    assert theirs.index("train.updates_per_epoch=7") < len(theirs) - 1


def test_every_planned_run_is_a_valid_config_of_its_method(tmp_path):
    """A sweep key that a method's config does not have, or a value it refuses, fails here on
    the CPU rather than after a GPU machine was started."""
    from iil_jax import config as config_lib

    args = table2.parse(["--out", "x"])
    for run in table2.plan(list(table2.PAPER), [0, 1]):
        cmd = table2.command(run, tmp_path, args)
        path, sets = cmd[cmd.index("--config") + 1], cmd[cmd.index("--set") + 1 :]
        cfg = config_lib.load_config(path, sets)
        assert cfg.train.method == run["method"]
    hil = table2.EXTRA["hil_serl"]["reference"]
    cfg = config_lib.load_config(table2.ROOT / "configs" / "hil_serl.yaml", list(hil))
    assert cfg.train.interventions_offline and cfg.agent.critic_actor_ratio == 2
    assert cfg.agent.discount == 0.97


def test_bad_arguments_are_refused_naming_the_flag(capsys):
    for argv, flag in (
        (["--methods", "ppo"], "--methods"),
        (["--seeds", "0,0"], "--seeds"),
        (["--settings", "utd9"], "--settings"),
        (["--env-steps", "0"], "--env-steps"),
        (["--jobs", "0"], "--jobs"),
    ):
        with pytest.raises(SystemExit):
            table2.parse(["--out", "x", *argv])
        assert flag in capsys.readouterr().err


def test_runs_side_by_side_that_fail_are_all_tried_and_named(tmp_path, capsys):
    # a key no config has: each process refuses it before compiling, so this takes seconds
    argv = ["--out", str(tmp_path), "--methods", "bc,qc_fql", "--seeds", "0", "--settings",
            "utd200", "--jobs", "2", "--set", "train.no_such_key=1"]  # fmt: skip
    with pytest.raises(SystemExit, match="failed") as err:
        table2.main(argv)
    assert "bc/demos/seed0" in str(err.value) and "qc_fql/utd200/seed0" in str(err.value)
    for key in ("bc/demos/seed0", "qc_fql/utd200/seed0"):
        assert "no_such_key" in (tmp_path / "runs" / key / "train.log").read_text()
    started = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]
    assert len(started) == 2
    # each run records the other as sharing its machine; the report names them
    for key, other in (
        ("bc/demos/seed0", "qc_fql/utd200/seed0"),
        ("qc_fql/utd200/seed0", "bc/demos/seed0"),
    ):
        record = json.loads((tmp_path / "runs" / key / table2.SHARING).read_text())
        assert record == {"shared_with": [other]}


def test_the_sharing_record_adds_neighbours_and_says_what_it_does_not_know(tmp_path):
    table2.note_sharing(tmp_path)
    assert table2._shared(json.loads((tmp_path / table2.SHARING).read_text())) == "none"
    table2.note_sharing(tmp_path, "qc_fql/utd200/seed0")
    table2.note_sharing(tmp_path, "qc_fql/utd200/seed1")  # one setting's runs: named once
    record = json.loads((tmp_path / table2.SHARING).read_text())
    assert record == {"shared_with": ["qc_fql/utd200/seed0", "qc_fql/utd200/seed1"]}
    assert table2._shared(record) == "qc_fql/utd200"
    assert table2._shared(None) == "not recorded"
    older = tmp_path / "older"  # resumed from an older driver's run, which kept no record
    older.mkdir()
    table2.note_sharing(older, resumed=True)
    table2.note_sharing(older, "bc/demos/seed0")
    assert "before: not recorded" in table2._shared(
        json.loads((older / table2.SHARING).read_text())
    )
    made = {"shared_with": [], "recorded": "afterwards, from the start times"}
    (older / table2.SHARING).write_text(json.dumps(made))
    table2.note_sharing(older, "bc/demos/seed0")  # keeps the note on how it was made
    assert table2._shared(json.loads((older / table2.SHARING).read_text())) == (
        "bc/demos (recorded afterwards)"
    )


@pytest.mark.slow  # three tiny training processes (18 min on 2 shared CPU cores, compilation)
def test_the_table_resumes_where_it_stopped(tmp_path):
    base = ["--out", str(tmp_path), "--methods", "bc,qc_fql", "--seeds", "0", "--settings",
            "utd200", "--env-steps", "20", "--set", *TINY]  # fmt: skip
    assert table2.main([*base, "--max-runs", "1"]) == 0  # stopped after BC
    bc = table2.status(tmp_path / "runs" / "bc/demos/seed0")
    assert bc[0] == "done"
    assert table2.status(tmp_path / "runs" / "qc_fql/utd200/seed0")[0] == "new"
    stamp = (bc[1] / "final_eval.json").stat().st_mtime_ns
    assert table2.main(base) == 0  # trains what is missing, keeps what is done
    assert (bc[1] / "final_eval.json").stat().st_mtime_ns == stamp
    state, run = table2.status(tmp_path / "runs" / "qc_fql/utd200/seed0")
    assert state == "done"
    # interrupted after its last checkpoint: continued from it, not restarted
    (run / "final_eval.json").unlink()
    assert table2.status(tmp_path / "runs" / "qc_fql/utd200/seed0") == ("partial", run)
    assert table2.main(base) == 0
    assert table2.status(tmp_path / "runs" / "qc_fql/utd200/seed0") == ("done", run)
    report = json.loads((tmp_path / "table2.json").read_text())
    assert set(report["table"]) == {"bc", "qc_fql"}
    assert (tmp_path / "fig3.png").stat().st_size > 0
    text = (tmp_path / "table2.md").read_text()
    assert "Ours (full)" in text and "BC" in text and "93.3%" in text


def test_the_ordering_against_the_papers_is_kendalls_tau_over_method_pairs():
    paper = {m: v / 100 for m, (_, v) in table2.PAPER.items()}
    same = table2._ordering(paper)
    assert same["ours"] == same["paper"] and same["kendall_tau"] == 1.0
    assert table2._ordering({m: -v for m, v in paper.items()})["kendall_tau"] == -1.0
    # one pair swapped of 10 (9 agree, 1 disagrees), and a tie that counts as neither
    swapped = {**paper, "bc": 0.5}  # above "without interventions" (0.367), below HIL-SERL
    assert table2._ordering(swapped)["kendall_tau"] == pytest.approx(8 / 10)
    tied = {**paper, "bc": paper["qc_fql_no_interv"]}
    assert table2._ordering(tied)["kendall_tau"] == pytest.approx(9 / 10)
    assert table2._ordering({"bc": 0.3}) is None


def test_the_committed_table_is_what_the_report_makes_of_its_runs(tmp_path):
    """experiments/table2/ holds the table's run files (no checkpoints) and its report:
    redrawn from those files, the report is the committed one, figure for figure."""
    import shutil

    committed = _FILE.parent / "table2"
    shutil.copytree(committed / "runs", tmp_path / "runs")
    command = (committed / "table2.md").read_text().split("`")[1].split()[2:]  # after the script
    out = command.index("--out") + 1
    assert table2.main([*command[:out], str(tmp_path), *command[out + 1 :], "--report-only"]) == 0
    want = json.loads((committed / "table2.json").read_text())
    assert json.loads((tmp_path / "table2.json").read_text()) == want
    body = lambda p: p.read_text().split("\n", 3)[3]  # the header names its --out
    assert body(tmp_path / "table2.md") == body(committed / "table2.md")
    assert len(want["table"]) == 5 and want["best"]["qc_fql"] == "utd2000"
    for method in ("qc_fql", "fql_h1", "hil_serl", "qc_fql_no_interv"):  # the sweep is complete
        for setting in ("utd200", "utd2000"):
            seeds = want["table"][method][setting]["seeds"]
            assert [s["seed"] for s in seeds] == [0, 1, 2, 3, 4], (method, setting)


def test_training_success_is_the_last_three_epochs_alone_and_helped(tmp_path):
    """The paper's Table 2 rates are computed during training: the report gives the last 3
    epochs' training success, seated alone and with takeovers; an epoch in which no episode
    ended (NaN) is left out, and BC, which has no training episodes, shows none."""
    rows = [
        {"seed": 0, "stage": "after_bc", "step": 0, "eval/success_rate": 0.5, "time/elapsed_s": 1.0}
    ]
    alone = [0.1, 0.2, float("nan"), 0.6]
    for i, a in enumerate(alone):
        rows.append({"seed": 0, "stage": "online", "step": 10 * (i + 1), "time/elapsed_s": 1.0,
                     "installer/intervention_rate": 0.1, "train/autonomous_success_rate": a,
                     "train/success_rate": 0.9})  # fmt: skip
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    final = {"seeds": [0], "per_seed": [{"eval/success_rate": 0.7, "eval/episodes": 4}]}
    (tmp_path / "final_eval.json").write_text(json.dumps(final))
    (tmp_path / "config.yaml").write_text("env:\n  control_dt: 0.1\n")
    (seed,) = table2.read_run(tmp_path)
    assert seed["train_success_alone"] == pytest.approx(0.4)  # (0.2 + 0.6) / 2
    assert seed["train_success"] == pytest.approx(0.9)
    assert table2._train_success([seed]) == "40.0% (90.0%)"
    bc = {"train_success_alone": None, "train_success": None}
    assert table2._train_success([bc]) == "-"


def test_each_run_names_the_card_it_recorded(tmp_path):
    """Minutes compare only on one card: the report reads each run's device from its final
    evaluation (the trainer's `machine` record); a run without one is shown as unknown."""
    assert table2._card("gpu NVIDIA H100 80GB HBM3") == "H100"
    assert table2._card("gpu NVIDIA H200") == "H200"
    assert table2._card("cpu cpu") == "cpu"
    assert table2._card(None) == "?"
    rows = [
        {"seed": 0, "stage": "final", "step": 0, "eval/success_rate": 1.0, "time/elapsed_s": 1.0}
    ]
    (tmp_path / "metrics.jsonl").write_text(json.dumps(rows[0]) + "\n")
    (tmp_path / "config.yaml").write_text("env:\n  control_dt: 0.1\n")
    final = {"seeds": [0], "per_seed": [{"eval/success_rate": 1.0, "eval/episodes": 4}]}
    (tmp_path / "final_eval.json").write_text(json.dumps(final))
    assert table2.read_run(tmp_path)[0]["card"] == "?"
    final["machine"] = {"device": "gpu NVIDIA H200", "jax": "0.11.2"}
    (tmp_path / "final_eval.json").write_text(json.dumps(final))
    assert table2.read_run(tmp_path)[0]["card"] == "H200"


def test_held_out_hazards_are_shares_of_every_seeds_episodes():
    seeds = [
        {"episodes": 256, "hazards": {"excess_wedge": 2, "excess_force": 0, "suction_lost": 0}},
        {"episodes": 256, "hazards": {"excess_wedge": 10, "excess_force": 4, "suction_lost": 0}},
    ]
    assert table2._hazards(seeds) == "2.3% / 0.8%"  # 12 and 4 of 512
    assert table2._hazards([{"episodes": 256, "hazards": {}}]) == "-"  # a run without the count
