"""Studio session and recorder: save and discard, bad frames, teleop, registry, playback.

The control loop is driven by calling `tick()` directly (no thread), so the tests are exact.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.retarget import keypoints as K
from backend.retarget.synthetic import SyntheticDemonstrator
from backend.sim import tasks
from backend.studio.recorder import Recorder, RecorderError, RecordingMeta
from backend.studio.server import SessionLimitError, SessionNotFound, SessionRegistry
from backend.studio.session import StudioSession
from backend.studio.settings import SessionError, SessionSettings
from backend.studio.tracking import RealTimeMonitor


def _frames(session: StudioSession, steps: int, seed: int = 1) -> list[K.KeypointFrame]:
    demo = SyntheticDemonstrator(tasks.load("relocate"), seed=seed)
    return demo.episode(session.sim.get_state(), steps=steps, seed=seed)


@pytest.fixture
def session(store):
    s = StudioSession("test", SessionSettings(input_source="stream", demonstrator="tester",
                                              seed=3), store=store)
    yield s
    s.close()


def _drive(session: StudioSession, frames: list[K.KeypointFrame], start_seq: int = 0) -> None:
    for i, frame in enumerate(frames):
        session.submit_frame(frame, start_seq + i)
        session.tick()


def test_record_and_save_stores_everything(session, store):
    init = session.sim.get_state()
    frames = _frames(session, 40)
    session.record_start()
    _drive(session, frames)
    result = session.record_save(tags=["unit"], notes="from a test")
    assert result["steps"] == 40
    record = store.demos.get(result["demo_id"])
    assert (record.task, record.source, record.demonstrator) == ("relocate", "stream", "tester")
    assert record.length == 40 and record.control_mode == "position"
    assert record.pso_enabled is False and record.has_keypoints and record.tags == ["unit"]
    assert record.extra["studio_session"] == "test" and record.extra["seed"] == 3
    assert record.extra["input_source"] == "stream" and record.extra["keypoint_steps"] == 40
    traj = store.demos.load(result["demo_id"])
    assert traj.observations.shape == (40, 39) and traj.actions.shape == (40, 30)
    assert traj.qpos.shape == (40, session.sim.model.nq)
    assert traj.qvel.shape == (40, session.sim.model.nv)
    assert traj.pso_active.shape == (40,) and traj.goal_achieved.shape == (40,)
    assert np.allclose(traj.keypoints[-1], frames[-1].keypoints)  # raw tracker keypoints
    for key, value in init.items():
        assert np.allclose(traj.init_state[key], value), key
    assert np.allclose(traj.qpos[0], init["qpos"])  # first step starts at the init state
    assert session.recorder.state == "idle"


def test_a_velocity_control_session_records_in_the_velocity_mdp(store, tmp_path, capsys):
    """The studio's velocity control drives the velocity-control MDP: its demos carry the
    hand's joint velocities, and `dexstudio demos replay` replays them in that MDP (in the
    position MDP the same actions would mean positions)."""
    from backend.cli import main as dexstudio

    session = StudioSession("velocity", SessionSettings(
        input_source="stream", demonstrator="tester", seed=3, control_mode="velocity"),
        store=store)
    try:
        assert session.task.config.control == "velocity"
        session.record_start()
        _drive(session, _frames(session, 30))
        demo_id = session.record_save()["demo_id"]
    finally:
        session.close()
    record, traj = store.demos.get(demo_id), store.demos.load(demo_id)
    assert record.control_mode == "velocity" and traj.observations.shape == (30, 63)
    assert dexstudio(["demos", "replay", "--db", str(store.path), "--task", "relocate",
                      "--demos", f"ids:{demo_id}", "--save"]) == 0
    (copy_id,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["saved_ids"]
    assert store.demos.get(copy_id).control_mode == "velocity"
    replayed = store.demos.load(copy_id)
    np.testing.assert_allclose(replayed.qpos, traj.qpos, atol=1e-6)  # the same motion


def test_discard_and_close_store_nothing(session, store):
    frames = _frames(session, 20)
    session.record_start()
    _drive(session, frames[:10])
    assert session.record_discard()["dropped_steps"] == 10
    assert store.demos.count() == 0
    session.record_start()
    _drive(session, frames[10:], start_seq=10)
    assert session.recorder.length == 10
    session.close()  # a client going away mid-recording: only the unsaved episode is lost
    assert store.demos.count() == 0


def test_bad_frames_are_reported_and_the_session_goes_on(session):
    replies = []
    session.add_listener(replies.append)
    frames = _frames(session, 12)
    session.record_start()
    _drive(session, frames[:6])
    # A frame that passes the socket's checks but goes back in time: the retargeter rejects
    # it, the session answers with an error and holds the last targets.
    stale = K.KeypointFrame(keypoints=frames[2].keypoints, t=frames[2].t)
    session.submit_frame(stale, 99)
    session.tick()
    _drive(session, frames[6:], start_seq=6)
    errors = [r for r in replies if r["type"] == "error"]
    assert len(errors) == 1 and errors[0]["code"] == "bad_keypoints" and errors[0]["seq"] == 99
    states = [r for r in replies if r["type"] == "state"]
    assert [s["seq"] for s in states] == [*range(6), *range(6, 12)]
    assert session.recorder.length == 13  # the rejected frame's tick was still recorded
    assert session.frames_rejected == 1 and session.frames_accepted == 12


def test_superseded_frames_are_counted_not_queued(session):
    frames = _frames(session, 6)
    for i, frame in enumerate(frames):
        session.submit_frame(frame, i)
    session.tick()
    assert session.frames_superseded == 5 and session.frames_accepted == 1


def test_settings_changes_refused_while_recording(session):
    session.record_start()
    with pytest.raises(SessionError, match="stop the recording"):
        session.configure(task="door")
    with pytest.raises(SessionError, match="stop the recording"):
        session.reset(5)
    session.record_stop()
    session.tick()
    with pytest.raises(SessionError, match="save or discard"):
        session.configure(pso_enabled=True)
    session.record_discard()
    session.configure(task="door")
    assert session.task.name == "door" and session.sim.model.nu == 28


def test_teleop_moves_the_hand_towards_the_gizmo(store):
    session = StudioSession("teleop", SessionSettings(input_source="teleop"), store=store)
    try:
        session.tick()
        palm0 = session.task.palm_position(session.sim.data).copy()
        session.set_teleop(position=session.teleop.wrist_rest + np.array([0.0, 0.08, 0.06]),
                           grasp=0.5)
        for _ in range(120):
            session.tick()
        moved = session.task.palm_position(session.sim.data) - palm0
        assert moved[1] > 0.05 and moved[2] > 0.03, moved  # base z cannot go below 0
        with pytest.raises(SessionError):
            session.set_teleop(grasp=1.5)
    finally:
        session.close()


def test_playback_shows_the_recorded_steps(session, store):
    frames = _frames(session, 15)
    session.record_start()
    _drive(session, frames)
    demo_id = session.record_save()["demo_id"]
    traj = store.demos.load(demo_id)
    status = session.play_demo(demo_id)
    assert status["length"] == 15 and session.mode == "playback"
    session.seek(7)
    assert np.allclose(session.sim.data.qpos, traj.qpos[7])
    with pytest.raises(SessionError, match="live mode"):
        session.record_start()
    session.go_live()
    assert session.mode == "live"


def test_recorder_limits():
    recorder = Recorder(max_steps=3)
    with pytest.raises(RecorderError, match="nothing recorded"):
        recorder.trajectory()
    recorder.start({"qpos": np.zeros(2)}, RecordingMeta("relocate", "a", "teleop", "position", False))
    step = (np.zeros(39), np.zeros(30), 0.0, False, np.zeros(36), np.zeros(36), None, False,
            np.zeros(39))
    assert [recorder.record_step(*step) for _ in range(4)] == [False, False, True, False]
    assert recorder.state == "stopped" and recorder.length == 3
    assert recorder.trajectory().keypoints is None  # teleop: no tracker keypoints


def test_real_time_monitor_says_slow_motion_only_once_it_lasts():
    """A clock of our own: the verdict depends on the readings, not on this machine."""
    monitor = RealTimeMonitor(threshold=0.95, hold_s=1.0, warmup_s=1.5)
    monitor.restart(0.0)
    assert monitor.update(10.0, 100.0, 0.5)["behind"] is False  # the meter is still filling
    assert monitor.update(41.0, 100.0, 2.0) == {"factor": 0.41, "target_hz": 100.0,
                                                "behind": False, "behind_s": 0.0}
    assert monitor.update(41.0, 100.0, 2.5)["behind"] is False  # 0.5 s below: not yet
    late = monitor.update(40.0, 100.0, 3.2)
    assert late["behind"] is True and late["behind_s"] == pytest.approx(1.2)
    assert monitor.update(99.0, 100.0, 3.5)["behind"] is False  # caught up: forgotten at once
    assert monitor.update(50.0, 100.0, 3.6)["behind_s"] == 0.0


def test_recorder_stores_how_fast_the_take_ran():
    ticks = iter(np.arange(0.0, 10.0, 0.025))  # a step every 25 ms: 40 Hz against 100 Hz
    recorder = Recorder(max_steps=50, clock=lambda: float(next(ticks)))
    meta = RecordingMeta("relocate", "a", "teleop", "position", False,
                         extra={"control_rate_hz": 100.0})
    recorder.start({"qpos": np.zeros(2)}, meta)
    assert recorder.status()["real_time_factor"] is None  # no steps yet
    step = (np.zeros(39), np.zeros(30), 0.0, False, np.zeros(36), np.zeros(36), None, False,
            np.zeros(39))
    for _ in range(11):
        recorder.record_step(*step)
    assert recorder.status()["real_time_factor"] == pytest.approx(0.4)


def test_registry_cap_and_reaping(store):
    created = []

    def factory(session_id, settings, *, store, owner):
        s = StudioSession(session_id, settings, store=store, owner=owner)
        created.append(s)
        return s

    registry = SessionRegistry(store, max_sessions=2, idle_timeout_s=0.0, session_factory=factory)
    try:
        a = registry.create(SessionSettings())
        b = registry.create(SessionSettings(), owner="bob")
        assert a.id != b.id and b.owner == "bob"
        with pytest.raises(SessionLimitError):
            registry.create(SessionSettings())
        b.socket_opened()  # b has a client; a has none
        assert registry.reap() == [a.id]
        with pytest.raises(SessionNotFound):
            registry.get(a.id)
        assert registry.get(b.id) is b
        registry.create(SessionSettings())  # a's slot is free again
    finally:
        registry.close_all()
    assert all(s.closed for s in created)


def test_settings_are_range_checked(session):
    from backend.studio.settings import SettingsError

    for bad in ({"pso": {"n_particles": 10**9}}, {"pso": {"iterations": 0}},
                {"pso": {"c1": float("nan")}}, {"pso": {"n_particles": "16"}},
                {"pso": {"swarm": 3}}, {"control_rate_hz": 0.0}, {"task": "juggle"},
                {"input_source": "telepathy"}, {"demonstrator": ""}, {"colour": "red"}):
        with pytest.raises(SettingsError):
            session.configure(**bad)
    assert session.settings.pso == {} and session.settings.task == "relocate"
    with pytest.raises(SettingsError):
        session.reset(-1)


def test_tracking_feedback_lost_low_confidence_and_the_retargeting_error(session):
    """What the page and the scene show of the tracked hand: none before any frame, ok with
    the fingertip error as a number, low confidence, lost after half a second without frames
    (its ghost is then hidden in the scene)."""
    import dataclasses

    assert session.status()["tracking"] == "none" and session.status()["tracking_error_mm"] is None
    frames = _frames(session, 30)
    _drive(session, frames)
    status = session.status()
    assert status["tracking"] == "ok"
    error = status["tracking_error_mm"]
    assert error is not None and 0.0 < error < 500.0  # robot fingertips near the tracked ones
    assert session._overlay().ghost is not None
    unsure = dataclasses.replace(frames[-1], confidence=np.full(21, 0.3), t=frames[-1].t + 0.01)
    _drive(session, [unsure], start_seq=30)
    assert session.tracking() == "low_confidence" and session._overlay().ghost_low_confidence
    later = session.last_frame_at + 0.6
    assert session.tracking(now=later) == "lost"
    session.last_frame_at -= 0.6  # as if the tracker had been silent for 0.6 s
    assert session._overlay().ghost is None


def test_calibration_from_a_still_open_hand_is_stored_and_used(session, store):
    """The page's calibration: the open hand held still in view → scale factors stored for
    the demonstrator and used from the next frame on; too few frames, or a moving hand, are
    refused with a reason and store nothing."""
    from backend.retarget.calibration import HandCalibration

    with pytest.raises(SessionError, match="only 0 tracked frame"):
        session.calibrate(2.0)
    demo = SyntheticDemonstrator(tasks.load("relocate"), seed=4)
    capture = demo.neutral_capture(frames=40, seed=4)
    moving = [K.KeypointFrame(keypoints=kp + np.array([0.005 * i, 0.0, 0.0]), t=0.01 * i)
              for i, kp in enumerate(capture)]
    _drive(session, moving)
    with pytest.raises(SessionError, match="the hand moved"):
        session.calibrate(10.0)
    assert store.demonstrators.get_calibration("tester") is None
    still = [K.KeypointFrame(keypoints=kp, t=1.0 + 0.01 * i) for i, kp in enumerate(capture)]
    _drive(session, still, start_seq=40)
    result = session.calibrate(0.5)  # tracker time: the still frames only (t 1.0-1.39 s)
    assert result["frames"] == len(still) and result["stored"] and 0.2 <= result["scale"] <= 5.0
    stored = HandCalibration.from_dict(store.demonstrators.get_calibration("tester"))
    assert stored.scale == pytest.approx(result["scale"])
    assert session.retargeter.calibration.scale == pytest.approx(result["scale"])


@pytest.mark.parametrize("task", ["relocate", "door"])
def test_the_status_panel_says_how_to_demonstrate_the_task(store, task):
    from types import SimpleNamespace

    from backend.retarget.task_registry import retarget_task
    from backend.studio.gui import StudioGui

    class Markdown:  # the one part of viser's GUI handle the panel uses
        content = ""

    panel = Markdown()
    client = SimpleNamespace(gui=SimpleNamespace(add_markdown=lambda text: panel))
    s = StudioSession("howto", SessionSettings(input_source="stream", task=task, seed=3),
                      store=store)
    try:
        StudioGui(s, SimpleNamespace(client=client)).update_status()
    finally:
        s.close()
    assert f"**{task}**" in panel.content
    assert f"*How to: {retarget_task(task).how_to}*" in panel.content
    if task == "door":
        assert "let go half-way" in panel.content
