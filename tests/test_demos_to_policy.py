"""benchmarks/demos_to_policy.py: its arguments (bad values refused by name) and tiny runs
that record and train relocate (both control modes) and door."""

from __future__ import annotations

import json

import pytest

from backend.store import Store
from tests.helpers.scripts import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("demos_to_policy")


def test_defaults_and_seed_list(bench):
    args = bench.parse_args(["--task", "relocate", "--demonstrator-seed", "7"])
    assert args.seeds == [0, 1, 2, 3] and args.algo == "dapg" and args.control == "position"
    assert args.episodes == 25 and args.iterations == 100 and args.final_episodes == 100
    args = bench.parse_args(["--task", "relocate", "--demonstrator-seed", "8", "--seeds", "2,5",
                             "--algo", "airl-mask", "--synthetic", "lift_squeeze_mm=4"])
    assert args.seeds == [2, 5] and args.algo == "airl-mask"


@pytest.mark.parametrize(("argv", "named"), [
    (["--seeds", "0,x"], "--seeds"),
    (["--seeds", "0,-1"], "--seeds"),
    (["--seeds", "1,1"], "--seeds"),
    (["--algo", "ppo"], "--algo"),
    (["--episodes", "0"], "--episodes"),
    (["--iterations", "-3"], "--iterations"),
    (["--noise-mm", "-1"], "--noise-mm"),
    (["--synthetic", "grip=2"], "grip=2"),
    (["--synthetic", "carry_s=fast"], "carry_s=fast"),
    (["--synthetic", "noise_mm=-1"], "SyntheticConfig.noise_mm must be in [0.0, 100.0]"),
    (["--control", "torque"], "--control"),
])
def test_bad_values_are_refused_by_name(bench, capsys, argv, named):
    with pytest.raises(SystemExit) as exc:
        bench.parse_args(["--task", "relocate", "--demonstrator-seed", "7", *argv])
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


def test_task_and_demonstrator_seed_are_required(bench, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--task", "relocate-v9", "--demonstrator-seed", "7"])
    assert "relocate-v9" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.parse_args(["--task", "relocate"])
    assert "--demonstrator-seed" in capsys.readouterr().err


def test_every_demonstrable_task_takes_its_own_demonstrator_settings(bench, capsys):
    # door's demonstrator turns a latch; relocate's has no such setting, and the other way
    # round for the carry.
    args = bench.parse_args(["--task", "door", "--demonstrator-seed", "7",
                             "--synthetic", "latch_turn_rad=1.5"])
    assert args.task == "door"
    for task in ("hammer", "pen"):
        assert bench.parse_args(["--task", task, "--demonstrator-seed", "1"]).task == task
    with pytest.raises(SystemExit):
        bench.parse_args(["--task", "door", "--demonstrator-seed", "7", "--synthetic",
                          "carry_s=0.5"])
    assert "carry_s" in capsys.readouterr().err


@pytest.mark.parametrize("control", ["position", "velocity"])
def test_a_tiny_run_prints_the_summary_keys_last(bench, capsys, tmp_path, control):
    out = tmp_path / "result.json"
    code = bench.main(["--task", "relocate", "--demonstrator-seed", "3", "--seeds", "0",
                       "--control", control,
                       "--episodes", "2", "--pso", "off", "--iterations", "1",
                       "--set", "trajectories=2", "--set", "eval_episodes=1",
                       "--final-episodes", "2", "--envs", "2", "--db", str(tmp_path / "d.sqlite"),
                       "--out", str(out)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(summary) == ["task", "control", "demonstrator_seed", "demos", "successful_demos",
                             "replay_successes", "bc_success", "runs", "seeds_at_90"]
    assert summary["demos"] == 2 and summary["control"] == control
    # Replaying the stored actions reproduces every recording, failures included.
    assert summary["replay_successes"] == summary["successful_demos"]
    (run,) = summary["runs"]
    assert list(run) == ["algo", "seed", "iterations_to_90", "final_success", "minutes"]
    assert run["algo"] == "dapg" and run["seed"] == 0 and 0.0 <= run["final_success"] <= 1.0
    assert json.loads(out.read_text())["histories"]["0"][0]["iteration"] == 1
    store = Store.open(tmp_path / "d.sqlite")
    try:
        (record, _) = store.demos.list()
        demo = store.demos.load(record.id)
    finally:
        store.close()
    # Velocity control records and trains in its own MDP: the hand's 24 joint velocities
    # follow the 39 observations of relocate.
    assert record.control_mode == control
    assert demo.obs_dim == {"position": 39, "velocity": 63}[control]


def test_a_tiny_door_run_records_and_trains_door(bench, capsys, tmp_path):
    code = bench.main(["--task", "door", "--demonstrator-seed", "3", "--seeds", "0",
                       "--episodes", "1", "--pso", "off", "--iterations", "1",
                       "--set", "trajectories=2", "--set", "eval_episodes=1",
                       "--final-episodes", "1", "--envs", "2", "--db", str(tmp_path / "d.sqlite"),
                       "--out", str(tmp_path / "result.json")])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["task"] == "door" and summary["demos"] == 1
    assert summary["replay_successes"] == summary["successful_demos"]
    store = Store.open(tmp_path / "d.sqlite")
    try:
        (record,) = store.demos.list()
        demo = store.demos.load(record.id)
    finally:
        store.close()
    assert record.task == "door" and demo.obs_dim == 39 and demo.actions.shape[1] == 28
