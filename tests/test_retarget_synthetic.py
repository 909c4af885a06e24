"""The synthetic demonstrator's timing and grip settings (and every task's demonstrator and
energy settings as settings: checked, `--synthetic` overrides, stored and read back), and what
`dexstudio demonstrate` stores: actions that reproduce the recording when replayed (what
training relies on)."""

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


@pytest.mark.parametrize(("pair", "named"), [
    ("grip=3", ["'grip=3'", "unknown SyntheticConfig setting 'grip'", "known: bone_jitter"]),
    ("noise_mm=-1", ["'noise_mm=-1'", "SyntheticConfig.noise_mm must be in [0.0, 100.0], "
                                      "got -1.0"]),
    ("carry_s=fast", ["'carry_s=fast'", "SyntheticConfig.carry_s: cannot read 'fast'"]),
    ("hand_size_range=1.2,1.0", ["hand_size_range must be (smallest, largest), "
                                 "got (1.2, 1.0)"]),
])
def test_demonstrate_refuses_a_bad_synthetic_setting_by_name(tmp_path, capsys, pair, named):
    db = tmp_path / "d.sqlite"
    code = main(["demonstrate", "--db", str(db), "--episodes", "1", "--synthetic", pair])
    err = capsys.readouterr().err
    assert code == 2
    for text in named:
        assert text in err, err
    assert not db.exists()  # refused before anything is recorded


@pytest.mark.parametrize(("pair", "named"), [
    ("pipeline_lag_steps=99", "--pso-set: PSOConfig.pipeline_lag_steps must be in [0, 10], got 99"),
    ("swarm=3", "unknown PSOConfig setting 'swarm'"),
])
def test_demonstrate_refuses_a_bad_swarm_setting_by_name(tmp_path, capsys, pair, named):
    db = tmp_path / "d.sqlite"
    code = main(["demonstrate", "--db", str(db), "--episodes", "1", "--pso-set", pair])
    assert code == 2 and named in capsys.readouterr().err
    assert not db.exists()  # refused before the calibration or anything else is stored


def test_synthetic_overrides_are_typed_by_the_tasks_settings():
    from backend.commands.retarget import synthetic_overrides
    from backend.core.settings_model import ConfigError
    from backend.retarget.synthetic_door import DoorSyntheticConfig
    from backend.retarget.synthetic_hammer import HammerSyntheticConfig

    assert synthetic_overrides(["lift_squeeze_mm=4", "hand_size_range=0.8,1.0"]) == {
        "lift_squeeze_mm": 4.0, "hand_size_range": (0.8, 1.0)}
    assert synthetic_overrides(["strikes=3", "seat_first=off"], HammerSyntheticConfig) == {
        "strikes": 3, "seat_first": False}
    with pytest.raises(ConfigError, match=r"'strikes=2.5'.*strikes: cannot read '2.5' as "
                                          "integer") as bad:
        synthetic_overrides(["strikes=2.5"], HammerSyntheticConfig)
    assert bad.value.field == "strikes"
    # door's settings are not relocate's: a relocate phase is unknown there.
    with pytest.raises(ConfigError, match="unknown DoorSyntheticConfig setting 'carry_s'"):
        synthetic_overrides(["carry_s=0.3"], DoorSyntheticConfig)
    with pytest.raises(ConfigError, match=r"DoorSyntheticConfig.latch_turn_rad must be in "
                                          r"\[0.0, 1.8\], got 2.0") as bad:
        synthetic_overrides(["latch_turn_rad=2"], DoorSyntheticConfig)
    assert bad.value.field == "latch_turn_rad"


def _settings_classes():
    from backend.retarget.energies import DoorEnergyConfig, HammerEnergyConfig, PenEnergyConfig
    from backend.retarget.task_registry import RETARGET_TASKS

    return [*(entry.synthetic_config for entry in RETARGET_TASKS.values()),
            DoorEnergyConfig, HammerEnergyConfig, PenEnergyConfig]


@pytest.mark.parametrize("cls", _settings_classes(), ids=lambda cls: cls.__name__)
def test_demonstrator_and_energy_settings_round_trip_through_json(cls):
    # Not the defaults: every field changed within its range (numbers halfway to a bound,
    # tuples scaled, whole numbers one up, flags flipped), so that a field the round trip
    # lost or mangled would show.
    changes = {}
    for name, prop in cls.json_schema()["properties"].items():
        value = getattr(cls(), name)
        if isinstance(value, bool):
            changes[name] = not value
        elif isinstance(value, int):
            changes[name] = value + 1
        elif isinstance(value, float):
            low = prop.get("minimum", prop.get("exclusiveMinimum"))
            high = prop.get("maximum", prop.get("exclusiveMaximum"))
            changes[name] = (value + (high if value < high else low)) / 2
        elif isinstance(value, tuple):
            changes[name] = tuple(v * 0.9 for v in value)
    config = cls(**changes)
    assert all(getattr(config, k) != getattr(cls(), k) for k in changes)
    stored = json.loads(json.dumps(config.to_dict()))
    assert cls.from_dict(stored) == config
    assert cls.from_dict({}) == cls()


def test_relocate_settings_keep_their_stored_keys_and_take_whole_numbers():
    # The keys `dexstudio demonstrate` stores in a demo's extra["synthetic"] and
    # benchmarks/retarget.py prints: those of the settings' dataclass version.
    assert list(SyntheticConfig().to_dict()) == [
        "noise_mm", "occlusion_error_mm", "occlusion_time_s", "latency_s", "hand_size_range",
        "bone_jitter", "perception_error_m", "duration_jitter", "closure_timing_jitter_s",
        "closure_margin_mean_mm", "closure_margin_std_mm", "finger_margin_std_mm", "rate_hz",
        "reach_s", "descend_s", "close_s", "lift_delay_s", "lift_s", "carry_s",
        "lift_squeeze_mm"]
    config = SyntheticConfig(noise_mm=0, rate_hz=30, hand_size_range=[1, 1])
    assert config.noise_mm == 0.0 and isinstance(config.rate_hz, float)
    assert config.hand_size_range == (1.0, 1.0)
    assert config.replace(noise_mm=2).noise_mm == 2.0 and config.noise_mm == 0.0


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
