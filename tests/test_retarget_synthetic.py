"""The synthetic demonstrator's timing and grip settings, and what `dexstudio demonstrate`
stores: actions that reproduce the recording when replayed (what training relies on)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.cli import main
from backend.retarget.synthetic import SyntheticConfig, SyntheticDemonstrator
from backend.sim.env import Simulation
from backend.sim.replay import replay


def _plan(task, config, seed=3):
    demo = SyntheticDemonstrator(task, config=config, seed=1)
    state = task.sample_initial_state(np.random.default_rng(seed))
    return demo, demo.plan(state, np.random.default_rng(seed))


def test_default_plan_keeps_the_grasp_through_the_carry(task):
    demo, plan = _plan(task, SyntheticConfig())
    assert plan.held is None
    lift, _ = plan.lift_times
    _, closed = demo.intent(plan, lift + 0.01)
    _, carried = demo.intent(plan, plan.duration + 0.5)
    np.testing.assert_allclose(carried, closed)
    np.testing.assert_allclose(carried, plan.grasp)


def test_lift_squeeze_closes_further_from_the_lift_on_and_not_before(task):
    demo, base = _plan(task, SyntheticConfig())
    _, plan = _plan(task, SyntheticConfig(lift_squeeze_mm=4.0))
    # Same draws: the squeeze changes the grip, not the episode's timing or margins.
    assert plan.lift_times == base.lift_times and plan.duration == base.duration
    np.testing.assert_allclose(plan.margins_mm, base.margins_mm)
    lift, lifted = plan.lift_times
    _, before = demo.intent(plan, lift - 0.01)
    np.testing.assert_allclose(before, plan.grasp)
    _, after = demo.intent(plan, lifted + 0.01)
    np.testing.assert_allclose(after, plan.held)
    closing = demo.posture(1.0) - demo.posture(0.0)
    assert float((plan.held - plan.grasp) @ closing) > 0  # further along the closing motion


def test_phase_durations_set_the_plan(task):
    _, slow = _plan(task, SyntheticConfig())
    _, fast = _plan(task, SyntheticConfig(reach_s=0.2, descend_s=0.1, carry_s=0.25))
    assert fast.duration < slow.duration - 0.3
    assert fast.closure_times[0] < slow.closure_times[0]


@pytest.mark.parametrize("squeeze", ["0", "4"])
def test_demonstrate_stores_actions_that_replay_the_recording_exactly(tmp_path, capsys, task,
                                                                      squeeze):
    db = tmp_path / "demos.sqlite"
    assert main(["demonstrate", "--db", str(db), "--episodes", "2", "--pso", "on",
                 "--steps", "60", "--seed", "5", "--synthetic",
                 f"lift_squeeze_mm={squeeze}"]) == 0
    ids = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["ids"]
    from backend.store import Store

    store = Store.open(db)
    try:
        sim = Simulation(task)
        for demo in store.demos.load_many(ids):
            again = replay(task, demo, sim)
            # The simulator is deterministic and the recorded action is what was applied: the
            # replay lands on every recorded state (so a one-step inverse-dynamics relabel
            # would return the recorded action).
            np.testing.assert_array_equal(again.qpos, demo.qpos)
            np.testing.assert_array_equal(again.goal_achieved, demo.goal_achieved)
            np.testing.assert_allclose(again.rewards, demo.rewards)
    finally:
        store.close()


def test_demonstrate_refuses_an_unknown_synthetic_setting_by_name(tmp_path, capsys):
    code = main(["demonstrate", "--db", str(tmp_path / "d.sqlite"), "--episodes", "1",
                 "--synthetic", "grip=3"])
    assert code == 2
    assert "grip=3" in capsys.readouterr().err


def test_demonstrate_takes_the_target_rate_cutoff_and_refuses_a_negative_one(tmp_path, capsys):
    db = tmp_path / "d.sqlite"
    assert main(["demonstrate", "--db", str(db), "--episodes", "1", "--pso", "off",
                 "--steps", "20", "--target-rate-cutoff-hz", "3"]) == 0
    from backend.store import Store

    store = Store.open(db)
    try:
        [record] = store.demos.list()
        assert record.extra["retarget"]["target_rate_cutoff_hz"] == 3.0
    finally:
        store.close()
    assert main(["demonstrate", "--db", str(db), "--episodes", "1",
                 "--target-rate-cutoff-hz", "-1"]) == 2
    assert "-1" in capsys.readouterr().err


def test_low_passed_target_rates_make_the_recorded_command_steadier(task):
    from backend.retarget.calibration import calibrate
    from backend.retarget.ik import HandKinematics
    from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig, run_episode

    demo = SyntheticDemonstrator(task, seed=4)
    calibration = calibrate(demo.neutral_capture(), HandKinematics(task).rest)
    state = task.sample_initial_state(np.random.default_rng(2))
    frames = demo.episode(state, steps=80, seed=1)
    jitter = {}
    for cutoff in (0.0, 3.0):
        config = RetargetConfig(pso_enabled=False, target_rate_cutoff_hz=cutoff)
        rt = OnlineRetargeter(task, Simulation(task), config=config, calibration=calibration,
                              workspace=demo.workspace)
        traj, _ = run_episode(rt, frames, state)
        jitter[cutoff] = float(np.abs(np.diff(traj.actions, axis=0)).mean())
    # The rate terms differentiate tracking noise at 100 Hz (measured: 0.10 → 0.04 over 25
    # episodes with PSO); the low-pass must take most of that out.
    assert jitter[3.0] < 0.7 * jitter[0.0]
