"""door through the retargeter: the synthetic demonstrator's frames (its episode with PSO is
in test_retarget_episode.py), the door PSO energy, the studio's live keypoint stream and
`dexstudio demonstrate --task door`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.cli import main
from backend.retarget import keypoints as K
from backend.retarget.alignment import BaseKinematics
from backend.retarget.ik import HandKinematics
from backend.retarget.pso import GraspPSO, PSOConfig
from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig
from backend.retarget.synthetic_door import DoorDemonstrator, DoorSyntheticConfig
from backend.retarget.task_registry import make_demonstrator, retarget_task
from backend.sim.env import Simulation
from backend.sim.tasks import load
from backend.store import Store
from backend.studio.session import StudioSession
from backend.studio.settings import SessionSettings


@pytest.fixture(scope="module")
def door():
    return load("door")


def test_door_demonstrator_frames_are_valid_tracker_frames(door):
    demo = make_demonstrator(door, seed=3)
    assert isinstance(demo, DoorDemonstrator)
    state = door.sample_initial_state(np.random.default_rng(4))
    frames = demo.episode(state, steps=120, seed=3)
    assert len(frames) == 120
    for frame in frames:
        assert frame.keypoints.shape == (K.NUM_LANDMARKS, 3)
        K.validate_frame(frame, K.BoneLimits())
    assert np.all(np.diff([f.t for f in frames]) > 0)


def test_partial_base_fit_recovers_a_reachable_door_pose(door):
    base = BaseKinematics(door.model)
    assert base.n_joints == 4 and not base.complete
    palm = HandKinematics(door).palm_points
    q = np.array([0.0, 0.0, 0.3, -0.1, 0.2, 0.8])
    rot, pos = base.forward(q)
    np.testing.assert_allclose(base.inverse(rot, pos, anchor=palm.mean(axis=0)), q, atol=1e-6)
    with pytest.raises(ValueError, match="anchor"):
        base.inverse(rot, pos)


def test_door_energy_prefers_a_grip_on_the_handle_to_an_open_hand_away(door):
    demo = DoorDemonstrator(door, config=DoorSyntheticConfig(noise_mm=0.0, latency_s=0.0,
                                                             occlusion_error_mm=0.0), seed=0)
    state = door.sample_initial_state(np.random.default_rng(1))
    sim = Simulation(door)
    sim.reset(state)
    rt = OnlineRetargeter(door, sim, config=RetargetConfig(pso_enabled=False))
    pso = GraspPSO(door, sim, rt.control, PSOConfig(threads=1))
    try:
        away = pso.evaluate(sim, np.zeros(sim.model.nu), np.zeros(sim.model.nu),
                            np.zeros((1, len(pso.searched))))[0]
        assert not pso.active(sim)
        plan = demo.plan(state, np.random.default_rng(np.random.SeedSequence([0, 13])))
        closed = plan.closure_times[2]
        for frame in demo.episode(state, steps=int(closed * 100) + 3, seed=0):
            action, _ = rt.step(frame)
            rt.control.apply(sim, action)
        assert pso.active(sim)
        action, _ = rt.step(None)
        held = pso.evaluate(sim, rt.q_target, action, np.zeros((1, len(pso.searched))))[0]
    finally:
        pso.close()
        rt.close()
    assert held < away


def test_tasks_without_a_demonstrator_are_refused_by_name():
    with pytest.raises(KeyError, match="supported: relocate, door, hammer"):
        retarget_task("pen")


def test_studio_session_drives_the_door_hand_from_keypoints(store, door):
    session = StudioSession("door", SessionSettings(task="door", input_source="stream",
                                                    demonstrator="tester", seed=3), store=store)
    replies: list[dict] = []
    session.add_listener(replies.append)
    try:
        assert session.live_error is None and session.retargeter is not None
        demo = DoorDemonstrator(door, seed=1)
        frames = demo.episode(session.sim.get_state(), steps=70, seed=1)
        palm0 = session.task.palm_position(session.sim.data).copy()
        session.record_start()
        for i, frame in enumerate(frames):
            session.submit_frame(frame, i)
            session.tick()
        assert not [r for r in replies if r["type"] == "error"]
        moved = np.linalg.norm(session.task.palm_position(session.sim.data) - palm0)
        assert moved > 0.1  # towards the handle, 0.3–0.45 m away
        result = session.record_save(tags=["door"])
        record = store.demos.get(result["demo_id"])
        assert record.task == "door" and record.length == 70 and record.has_keypoints
    finally:
        session.close()


def test_demonstrate_door_stores_a_door_demo(tmp_path, capsys):
    db = tmp_path / "demos.sqlite"
    assert main(["demonstrate", "--db", str(db), "--task", "door", "--episodes", "1",
                 "--steps", "60", "--pso", "on", "--seed", "2"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 1 and len(summary["ids"]) == 1
    store = Store.open(db)
    record = store.demos.get(summary["ids"][0])
    assert record.task == "door" and record.source == "synthetic" and record.pso_enabled
    traj = store.demos.load(summary["ids"][0])
    assert traj.actions.shape == (60, 28) and traj.keypoints.shape == (60, 21, 3)
