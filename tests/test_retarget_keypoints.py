"""Keypoint frames, validation, sources and calibration; bad frames leave the retargeter as is."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.retarget import keypoints as K
from backend.retarget.calibration import HandCalibration, calibrate, palm_size
from backend.retarget.ik import HandKinematics
from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig
from backend.retarget.sources import (
    ListSource,
    RecordingSource,
    StreamSource,
    TeleopSource,
    write_jsonl,
    write_npz,
)
from backend.retarget.synthetic import SyntheticConfig, SyntheticDemonstrator
from backend.sim.env import Simulation


@pytest.fixture(scope="module")
def frames(task):
    demo = SyntheticDemonstrator(task, config=SyntheticConfig(noise_mm=2.0), seed=1)
    state = task.sample_initial_state(np.random.default_rng(0))
    return demo.episode(state, steps=12, seed=1)


def _bad_frames(good: K.KeypointFrame) -> dict[str, tuple[K.KeypointFrame, str]]:
    nan = good.keypoints.copy()
    nan[8, 1] = np.nan
    huge = good.keypoints.copy()
    huge[12] += np.array([10.0, 0.0, 0.0])  # a 10 m bone
    return {
        "nan": (K.KeypointFrame(nan, good.t + 1.0), "index_tip"),
        "shape": (K.KeypointFrame(good.keypoints[:20], good.t + 1.0), "shape (21, 3)"),
        "10 m bone": (K.KeypointFrame(huge, good.t + 1.0), "middle_dip→middle_tip"),
        "backwards": (K.KeypointFrame(good.keypoints.copy(), good.t - 0.5), "backwards"),
        "confidence": (K.KeypointFrame(good.keypoints.copy(), good.t + 1.0,
                                       confidence=np.full(21, 2.0)), "confidence"),
        "handedness": (K.KeypointFrame(good.keypoints.copy(), good.t + 1.0,
                                       handedness="both"), "handedness"),
    }


def test_valid_frames_pass_and_round_trip_through_json(frames):
    for frame in frames:
        K.validate_frame(frame)
    text = json.dumps(frames[0].to_json())
    back = K.KeypointFrame.from_json(json.loads(text))
    np.testing.assert_allclose(back.keypoints, frames[0].keypoints, atol=1e-6)
    assert back.t == frames[0].t and back.handedness == "right"


@pytest.mark.parametrize("case", ["nan", "shape", "10 m bone", "confidence", "handedness"])
def test_invalid_frames_are_rejected_with_a_clear_message(frames, case):
    bad, words = _bad_frames(frames[3])[case]
    with pytest.raises(K.KeypointError, match=words.replace("(", r"\(").replace(")", r"\)")):
        K.validate_frame(bad)


def test_json_frames_with_wrong_fields_are_rejected():
    with pytest.raises(K.KeypointError, match="unknown"):
        K.KeypointFrame.from_json({"t": 0.0, "keypoints": [], "colour": 1})
    with pytest.raises(K.KeypointError, match="needs 't'"):
        K.KeypointFrame.from_json({"keypoints": []})
    with pytest.raises(K.KeypointError, match="shape"):
        K.KeypointFrame.from_json({"t": 0.0, "keypoints": [[0.0, 0.0, 0.0]]})


def _state(rt: OnlineRetargeter) -> dict:
    return {"q": rt.q_target, "frames": rt.frames, "t": rt._clock.last_t,
            "filter": None if rt._filter.x is None else rt._filter.x.copy(),
            "ik": rt.ik.q.copy(), "qpos": rt.sim.data.qpos.copy()}


@pytest.mark.parametrize("case", ["nan", "shape", "10 m bone", "backwards", "confidence",
                                  "handedness"])
def test_the_retargeter_keeps_its_state_when_a_frame_is_rejected(task, frames, case):
    sim = Simulation(task)
    sim.reset(task.sample_initial_state(np.random.default_rng(0)))
    rt = OnlineRetargeter(task, sim, config=RetargetConfig(pso_enabled=False))
    for frame in frames[:4]:
        action, _ = rt.step(frame)
        rt.control.apply(sim, action)
    before = _state(rt)
    bad, _ = _bad_frames(frames[3])[case]
    with pytest.raises(K.KeypointError):
        rt.step(bad)
    after = _state(rt)
    np.testing.assert_array_equal(after["q"], before["q"])
    np.testing.assert_array_equal(after["filter"], before["filter"])
    np.testing.assert_array_equal(after["ik"], before["ik"])
    np.testing.assert_array_equal(after["qpos"], before["qpos"])
    assert after["frames"] == before["frames"] and after["t"] == before["t"]
    action, _ = rt.step(frames[4])  # and it carries on with the next good frame
    assert action.shape == (30,) and np.all(np.abs(action) <= 1.0)
    rt.close()


def test_recordings_round_trip_as_jsonl_and_npz(tmp_path, frames):
    state = {"qpos": np.zeros(36), "qvel": np.zeros(36), "obj_pos": np.array([0.0, 0.1, 0.035]),
             "target_pos": np.array([0.0, 0.0, 0.2])}
    for name, writer in (("rec.jsonl", write_jsonl), ("rec.npz", write_npz)):
        path = tmp_path / name
        writer(path, frames, init_state=state)
        rec = RecordingSource(path)
        assert len(rec.frames) == len(frames)
        np.testing.assert_allclose(rec.frames[5].keypoints, frames[5].keypoints, atol=1e-6)
        np.testing.assert_allclose(rec.init_state["obj_pos"], state["obj_pos"])
        assert len(list(rec)) == len(frames) and rec.exhausted
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(frames[0].to_json()) + "\n{not json\n")
    with pytest.raises(K.KeypointError, match=r"bad\.jsonl:2"):
        RecordingSource(bad)
    np.savez(tmp_path / "shape.npz", keypoints=np.zeros((3, 20, 3)))
    with pytest.raises(K.KeypointError, match=r"\(T, 21, 3\)"):
        RecordingSource(tmp_path / "shape.npz")


def test_stream_source_keeps_the_newest_frame_and_rejects_garbage(frames):
    stream = StreamSource()
    assert stream.poll() is None
    for frame in frames[:3]:
        stream.push(json.dumps(frame.to_json()))
    newest = stream.poll()
    assert newest.t == frames[2].t and stream.dropped == 2 and stream.poll() is None
    with pytest.raises(K.KeypointError, match="JSON"):
        stream.push("{oops")
    stream.close()
    assert stream.exhausted
    with pytest.raises(K.KeypointError, match="closed"):
        stream.push(frames[3])


def test_list_and_teleop_sources_yield_valid_frames(task):
    source = ListSource([])
    assert source.exhausted and source.poll() is None
    teleop = TeleopSource(task)
    teleop.set_pose([0.0, -0.2, 0.15], [0.2, 0.0, 0.0], closure=0.5)
    a, b = teleop.poll(), teleop.poll()
    K.validate_frame(a)
    assert b.t > a.t
    with pytest.raises(ValueError):
        teleop.set_pose([0.0, 0.0, 0.0], closure=1.5)


def test_calibration_recovers_hand_size(task):
    demo = SyntheticDemonstrator(task, config=SyntheticConfig(noise_mm=1.0), seed=3)
    robot = HandKinematics(task).rest
    cal = calibrate(demo.neutral_capture(frames=20), robot)
    scaled = cal.apply(demo.neutral_capture(frames=1, seed=5)[0])
    assert palm_size(scaled) == pytest.approx(palm_size(robot), rel=0.02)
    assert cal.scale == pytest.approx(1.0 / demo.hand_size, rel=0.05)
    back = HandCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.scale == cal.scale and back.finger_scale == cal.finger_scale
    with pytest.raises(ValueError):
        HandCalibration(scale=50.0)
