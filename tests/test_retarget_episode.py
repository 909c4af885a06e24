"""Synthetic episodes end to end (position with PSO for each demonstrable task, velocity),
the studio's live keypoint stream and `dexstudio demonstrate` for each task, and the two CLI
commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.cli import main
from backend.retarget import keypoints as K
from backend.retarget.calibration import calibrate
from backend.retarget.ik import HandKinematics
from backend.retarget.pso import PSOConfig
from backend.retarget.retargeter import (
    OnlineRetargeter,
    RetargetConfig,
    frames_to_ticks,
    retarget_frames,
    run_episode,
)
from backend.retarget.sources import write_jsonl
from backend.retarget.synthetic import SyntheticConfig, SyntheticDemonstrator
from backend.retarget.task_registry import make_demonstrator
from backend.sim.env import Simulation
from backend.sim.tasks import load
from backend.store import Store
from backend.studio.session import StudioSession
from backend.studio.settings import SessionSettings

# Per task: episode steps, action dims, the observation fields of the palm's offset to what
# the hand grasps (one field, or palm and object positions), and how near the hand must come
# (PSO only runs near it: 7.5 cm ball, 7 cm door handle, 8 cm hammer handle; pen's hand holds
# the pen from the start: None, its wrist must turn instead).
EPISODES = {"relocate": (110, 30, ("palm_to_object",), 0.05),
            "door": (100, 28, ("palm_to_handle",), 0.08),
            "hammer": (80, 26, ("palm_pos", "hammer_pos"), 0.05),
            "pen": (60, 24, None, None)}
# Per task: what the studio test's frames must move at the least — the palm, metres (door's
# handle is 0.3–0.45 m away, hammer's handle 0.12 m below the palm), or on pen's fixed mount
# the wrist, radians (the tracked hand's orientation bends it).
STUDIO_MOVES = {"door": ("palm", 0.1), "hammer": ("palm", 0.05), "pen": ("wrist", 0.05)}


def _hand_pose(session, part: str) -> np.ndarray:
    if part == "palm":
        return session.task.palm_position(session.sim.data).copy()
    return session.sim.data.qpos[:2].copy()  # pen's WRJ1, WRJ0


def _palm_to(task, observations: np.ndarray, fields: tuple[str, ...]) -> np.ndarray:
    offset = observations[:, task.obs_fields[fields[0]]]
    if len(fields) == 2:
        offset = offset - observations[:, task.obs_fields[fields[1]]]
    return np.linalg.norm(offset, axis=1)


@pytest.mark.parametrize("name", sorted(EPISODES))
def test_a_short_synthetic_episode_with_pso_runs_end_to_end(name):
    steps, act_dim, fields, near = EPISODES[name]
    task = load(name)
    demo = make_demonstrator(task, seed=2)
    calibration = calibrate(demo.neutral_capture(), HandKinematics(task).rest)
    state = task.sample_initial_state(np.random.default_rng(5))
    sim = Simulation(task)
    rt = OnlineRetargeter(task, sim, calibration=calibration,
                          config=RetargetConfig(pso=PSOConfig(seed=1)))
    try:
        traj, stats = run_episode(rt, demo.episode(state, steps=steps, seed=2), state)
    finally:
        rt.close()
    assert traj.length == steps and traj.obs_dim == task.obs_dim and traj.act_dim == act_dim
    assert traj.keypoints.shape == (steps, 21, 3)
    assert traj.pso_active.dtype == bool and 0 < stats.pso_steps == int(traj.pso_active.sum())
    assert np.all(np.abs(traj.actions) <= 1.0)
    if fields is None:  # a fixed wrist mount: the tracked hand's orientation bent the wrist
        assert np.ptp(traj.qpos[:, :2], axis=0).max() > 0.05
    else:
        palm_to = _palm_to(task, traj.observations, fields)
        assert palm_to.min() < near < palm_to[0]  # the hand started away and got there
    assert stats.mean_step_ms > 0 and stats.control_hz > 0
    if name == "relocate":
        assert traj.init_state["obj_pos"].shape == (3,)


@pytest.mark.parametrize("name", sorted(STUDIO_MOVES))
def test_demonstrator_frames_are_valid_tracker_frames(name):
    task = load(name)
    demo = make_demonstrator(task, seed=3)
    assert demo.task_name == name
    state = task.sample_initial_state(np.random.default_rng(4))
    frames = demo.episode(state, steps=120, seed=3)
    assert len(frames) == 120
    for frame in frames:
        assert frame.keypoints.shape == (K.NUM_LANDMARKS, 3)
        K.validate_frame(frame, K.BoneLimits())
    assert np.all(np.diff([f.t for f in frames]) > 0)


@pytest.mark.parametrize("name", sorted(STUDIO_MOVES))
def test_studio_session_drives_the_hand_from_keypoints(store, name):
    task = load(name)
    session = StudioSession(name, SessionSettings(task=name, input_source="stream",
                                                  demonstrator="tester", seed=3), store=store)
    replies: list[dict] = []
    session.add_listener(replies.append)
    try:
        assert session.live_error is None and session.retargeter is not None
        demo = make_demonstrator(task, seed=1)
        frames = demo.episode(session.sim.get_state(), steps=70, seed=1)
        part, least = STUDIO_MOVES[name]
        start = _hand_pose(session, part)
        session.record_start()
        for i, frame in enumerate(frames):
            session.submit_frame(frame, i)
            session.tick()
        assert not [r for r in replies if r["type"] == "error"]
        moved = _hand_pose(session, part) - start
        # towards what it grasps; pen's wrist turns with the tracked hand
        assert (np.linalg.norm(moved) if part == "palm" else np.abs(moved).max()) > least
        result = session.record_save(tags=[name])
        record = store.demos.get(result["demo_id"])
        assert record.task == name and record.length == 70 and record.has_keypoints
    finally:
        session.close()


@pytest.mark.parametrize("name", sorted(STUDIO_MOVES))
def test_demonstrate_stores_a_demo_of_the_task(tmp_path, capsys, name):
    db = tmp_path / "demos.sqlite"
    assert main(["demonstrate", "--db", str(db), "--task", name, "--episodes", "1",
                 "--steps", "60", "--pso", "on", "--seed", "2"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 1 and len(summary["ids"]) == 1
    store = Store.open(db)
    record = store.demos.get(summary["ids"][0])
    assert record.task == name and record.source == "synthetic" and record.pso_enabled
    traj = store.demos.load(summary["ids"][0])
    assert traj.actions.shape == (60, EPISODES[name][1])
    assert traj.keypoints.shape == (60, 21, 3)
    if name == "pen":  # the hand holds the pen from the first step: PSO is on at once
        assert traj.pso_active.any()
    store.close()


def test_velocity_control_records_joint_velocities():
    task = load("relocate", control="velocity")
    demo = SyntheticDemonstrator(task, config=SyntheticConfig(noise_mm=1.0), seed=4)
    state = task.sample_initial_state(np.random.default_rng(6))
    traj, _ = retarget_frames(task, demo.episode(state, steps=40, seed=4), state,
                                  config=RetargetConfig(control="velocity", pso_enabled=False))
    assert traj.obs_dim == 63  # 39 task observations + 24 hand joint velocities
    np.testing.assert_allclose(traj.observations[1:, 39:], traj.qvel[1:, 6:30])
    assert not traj.pso_active.any()


def test_frames_are_held_onto_control_ticks(task):
    demo = SyntheticDemonstrator(task, config=SyntheticConfig(rate_hz=30.0), seed=0)
    frames = demo.episode(task.sample_initial_state(np.random.default_rng(0)), steps=9)
    ticks = frames_to_ticks(frames, 0.01)
    assert len(ticks) == 28 and sum(t is not None for t in ticks) == 9
    assert ticks[0] is frames[0] and ticks[1] is None


def test_cli_demonstrate_and_retarget(tmp_path, capsys, task):
    db = tmp_path / "demos.sqlite"
    assert main(["demonstrate", "--db", str(db), "--episodes", "2", "--pso", "off",
                 "--steps", "40", "--noise-mm", "2", "--seed", "3"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["pso"] is False
    assert summary["control_hz"] > 0 and len(summary["ids"]) == 2
    store = Store.open(db)
    record = store.demos.get(summary["ids"][0])
    assert record.source == "synthetic" and record.demonstrator == "synthetic-3"
    assert store.demonstrators.get_calibration("synthetic-3")["scale"] > 0
    store.close()

    demo = SyntheticDemonstrator(task, seed=3)
    state = task.sample_initial_state(np.random.default_rng(9))
    path = tmp_path / "recording.jsonl"
    write_jsonl(path, demo.episode(state, steps=30, seed=1), init_state=state)
    assert main(["retarget", str(path), "--db", str(db), "--task", "relocate",
                 "--pso", "off"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] == 30 and result["pso"] is False
    assert main(["retarget", str(tmp_path / "missing.jsonl"), "--db", str(db)]) == 2
