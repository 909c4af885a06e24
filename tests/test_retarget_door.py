"""door through the retargeter: the synthetic demonstrator's frames and the door PSO energy
(its episode with PSO, the studio's live keypoint stream and `dexstudio demonstrate --task
door` are in test_retarget_episode.py, per task)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.core.settings_model import ConfigError
from backend.retarget.alignment import BaseKinematics
from backend.retarget.energies import DoorEnergyConfig
from backend.retarget.ik import HandKinematics
from backend.retarget.pso import GraspPSO, PSOConfig
from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig
from backend.retarget.synthetic_door import DoorDemonstrator, DoorSyntheticConfig
from backend.retarget.task_registry import retarget_task
from backend.sim.env import Simulation
from backend.sim.tasks import load


@pytest.fixture(scope="module")
def door():
    return load("door")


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


def test_door_energy_settings_are_checked():
    with pytest.raises(ConfigError, match=r"DoorEnergyConfig.grasp_ramp_m must be \(start > "
                                          r"full ≥ 0\), got \(0.03, 0.06\)") as bad:
        DoorEnergyConfig(grasp_ramp_m=(0.03, 0.06))
    assert bad.value.field == "grasp_ramp_m"
    with pytest.raises(ConfigError, match=r"DoorEnergyConfig.progress_rad must be in "
                                          r"\(0.0, 1.0\], got 0") as bad:
        DoorEnergyConfig(progress_rad=0)
    assert bad.value.field == "progress_rad"
    assert DoorEnergyConfig().replace(w_slip=0.2).w_slip == 0.2


def test_tasks_without_a_demonstrator_are_refused_by_name():
    with pytest.raises(KeyError, match="supported: relocate, door, hammer, pen"):
        retarget_task("juggle")
