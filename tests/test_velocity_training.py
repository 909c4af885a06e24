"""Velocity-control demos train in the velocity-control MDP, through the CLI and REST; a run
never mixes demos of the two MDPs, and saying so names the demos."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main as dexstudio
from backend.core.config import Settings
from backend.store import Store
from backend.store.demos import DemoValidationError


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A database with one position-control and one velocity-control relocate demo, both
    recorded by `dexstudio demonstrate`: (db, position id, velocity id)."""
    db = tmp_path_factory.mktemp("velocity") / "demos.sqlite"
    ids = {}
    for control in ("position", "velocity"):
        argv = ["demonstrate", "--db", str(db), "--episodes", "1", "--pso", "off",
                "--steps", "30", "--seed", "3", "--control", control]
        assert dexstudio(argv) == 0
        store = Store.open(db)
        (ids[control],) = store.demos.select("relocate", None, control=control)
        store.close()
    return db, ids["position"], ids["velocity"]


def test_selection_keeps_to_the_runs_mdp(recorded):
    db, position, velocity = recorded
    store = Store.open(db)
    try:
        assert store.demos.select("relocate") == [position, velocity]  # no control: every demo
        assert store.demos.select("relocate", "all", control="velocity") == [velocity]
        with pytest.raises(DemoValidationError, match=rf"\[{position}\] were recorded with "
                                                      "position control"):
            store.demos.select("relocate", f"ids:{position},{velocity}", control="velocity")
    finally:
        store.close()


def test_cli_trains_on_velocity_demos_with_task_set(recorded, tmp_path, capsys):
    db, _, velocity = recorded
    argv = ["train", "--algo", "bc", "--task", "relocate", "--db", str(db),
            "--set", "eval_episodes=1", "--iterations", "1", "--sampler", "serial"]
    assert dexstudio([*argv, "--task-set", "control=velocity", "--out", str(tmp_path / "v")]) == 0
    final = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    store = Store.open(db)
    try:
        run = store.runs.get(final["run_id"])
        assert run.task_overrides == {"control": "velocity"} and run.demo_ids == [velocity]
        _, meta, _ = store.runs.get_artifact(run.id, "policy_final")
        assert (meta["obs_dim"], meta["act_dim"]) == (63, 30)
    finally:
        store.close()
    config = json.loads((tmp_path / "v" / "config.json").read_text())
    assert config["task_overrides"] == {"control": "velocity"}
    # The policy evaluates in the MDP it was trained in; in the position MDP it is refused.
    policy = str(tmp_path / "v" / "policy.pt")
    assert dexstudio(["eval", policy, "--task", "relocate", "--task-set", "control=velocity",
                      "--episodes", "2", "--envs", "2"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 2
    assert dexstudio(["eval", policy, "--task", "relocate", "--episodes", "2"]) == 2
    assert "63" in capsys.readouterr().err
    # A bad task setting is named, and nothing is trained.
    assert dexstudio([*argv, "--task-set", "control=torque", "--out", str(tmp_path / "x")]) == 2
    assert "control" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_rest_refuses_demos_of_the_other_mdp_by_name(recorded):
    db, position, velocity = recorded
    app = create_app(Settings(db=db, auth=False, workers=0))
    with TestClient(app) as client:
        body = {"algo": "bc", "task": "relocate", "task_overrides": {"control": "velocity"}}
        refused = client.post("/api/runs", json={**body, "demos": f"ids:{position}"})
        assert refused.status_code == 422, refused.text
        detail = refused.json()["detail"][0]
        assert detail["loc"] == ["body", "demos"] and "position control" in detail["msg"]
        queued = client.post("/api/runs", json={**body, "demos": "all"})
        assert queued.status_code == 201, queued.text
        (run,) = queued.json()["runs"]
        assert run["demo_ids"] == [velocity]


def test_velocity_demos_round_trip_through_our_formats_only(recorded, tmp_path, capsys):
    db, _, velocity = recorded
    for fmt in ("npz", "json"):
        out = tmp_path / f"both.{fmt}"
        assert dexstudio(["demos", "export", "--db", str(db), "--task", "relocate", "--format",
                          fmt, "-o", str(out)]) == 0
        target = tmp_path / f"{fmt}.sqlite"
        assert dexstudio(["demos", "import", str(out), "--db", str(target),
                          "--task", "relocate"]) == 0
        store = Store.open(target)
        try:
            modes = [(r.control_mode, r.obs_dim) for r in store.demos.list()]
        finally:
            store.close()
        assert modes == [("position", 39), ("velocity", 63)]
    capsys.readouterr()
    # DAPG pickles and Minari datasets name the position-control MDP: refused by id.
    assert dexstudio(["demos", "export", "--db", str(db), "--task", "relocate", "--format",
                      "dapg", "-o", str(tmp_path / "x.pkl")]) == 2
    assert f"demo(s) [{velocity}] were recorded with velocity control" in capsys.readouterr().err
    assert not (tmp_path / "x.pkl").exists()


def test_masking_and_augmentation_in_the_velocity_mdp():
    """AIRL's masked reward sees the task's columns, not the hand's joint velocities after
    them; rotating a velocity-control sample keeps its yaw rate (a position target's yaw
    gets +θ)."""
    import numpy as np

    from backend.learn.airl import AIRLDiscriminator, reward_inputs
    from backend.learn.configs import make_config
    from backend.learn.maths import rotate_z, rotation_frame
    from backend.sim.tasks import load

    masked = make_config("airl", {"state_masking": True})
    for control, stop in (("position", 39), ("velocity", 39)):
        task = load("relocate", control=control)
        assert reward_inputs(masked, task) == (30, stop)
        disc = AIRLDiscriminator(task.obs_dim, (8,), *reward_inputs(masked, task))
        assert disc.in_shift.numel() == 9
    velocity = load("relocate", control="velocity")
    assert reward_inputs(make_config("airl"), velocity) == (0, None)  # unmasked: all 63
    angle = np.array([0.4])
    for control in ("position", "velocity"):
        task = load("relocate", control=control)
        frame = rotation_frame(task)
        obs, act = rotate_z(frame, np.zeros((1, task.obs_dim)), np.zeros((1, task.act_dim)), angle)
        yaw = task.augmentation.base_yaw[1]
        assert (act[0, yaw] != 0.0) == (control == "position")
        assert obs[0, task.augmentation.base_yaw[0]] != 0.0  # the yaw joint itself turns


def test_generate_and_import_name_the_mdp(tmp_path, capsys):
    """`demos generate --task-set control=velocity` stores velocity-control demos; an
    imported file with a control_mode that is no string or no mode is refused by value."""
    import io
    import re

    import numpy as np
    import torch

    from backend.learn.export import policy_to_dict
    from backend.learn.networks import GaussianMLPPolicy
    from backend.store.formats import write_demos
    from backend.store.transfer import import_demos

    policy = tmp_path / "velocity.pt"
    buffer = io.BytesIO()
    torch.save(policy_to_dict(GaussianMLPPolicy(63, 30, (8,)), task="relocate"), buffer)
    policy.write_bytes(buffer.getvalue())
    target = tmp_path / "generated.sqlite"
    argv = ["demos", "generate", "--db", str(target), "--task", "relocate", "--policy",
            str(policy), "--episodes", "2", "--envs", "2"]
    assert dexstudio(argv) == 2  # a 63-d policy does not fit the position MDP
    assert "63" in capsys.readouterr().err
    assert dexstudio([*argv, "--task-set", "control=velocity"]) == 0
    store = Store.open(target)
    try:
        assert {(r.control_mode, r.obs_dim) for r in store.demos.list()} == {("velocity", 63)}
        traj = store.demos.load(store.demos.list()[0].id)
        for bad in (["velocity"], "torque"):
            data = write_demos([(traj, {"control_mode": bad, "demonstrator": "x"})], "json")
            with pytest.raises(ValueError, match=re.escape(f"unknown control_mode {bad!r}")):
                import_demos(store, data, "json", "relocate")
        assert len(store.demos.list()) == 2  # nothing of the refused files was stored
    finally:
        store.close()
    assert np.isfinite(traj.observations).all()
