"""hammer through the retargeter: the wrist joining the base fit, the synthetic demonstrator's
plan and frames, and the terms of the hammer PSO energy (its episode with PSO, the studio's
live keypoint stream and `dexstudio demonstrate --task hammer` are in
test_retarget_episode.py, per task)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from backend.core.settings_model import ConfigError
from backend.retarget.alignment import BaseKinematics, align_base
from backend.retarget.energies import HammerEnergy, HammerEnergyConfig
from backend.retarget.ik import HandKinematics
from backend.retarget.pso import GraspPSO, PSOConfig
from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig
from backend.retarget.synthetic_hammer import (
    NAIL_AXIS,
    HammerDemonstrator,
    HammerSyntheticConfig,
)
from backend.sim.env import Simulation
from backend.sim.tasks import load

QUIET = HammerSyntheticConfig(noise_mm=0.0, latency_s=0.0, occlusion_error_mm=0.0)


@pytest.fixture(scope="module")
def hammer():
    return load("hammer")


def test_only_an_arm_that_cannot_turn_the_forearm_every_way_fits_the_wrist(hammer):
    base = BaseKinematics(hammer.model)
    assert base.n_joints == 2 and base.wrist is not None
    for name in ("relocate", "door"):
        assert BaseKinematics(load(name).model).wrist is None
        with pytest.raises(ValueError, match="wrist stays straight"):
            BaseKinematics(load(name).model).transform_points(
                np.zeros(6), np.zeros((1, 3)), np.array([0.1, 0.0]))


def test_wrist_kinematics_match_mujoco(hammer):
    model = hammer.model
    data = mujoco.MjData(model)
    base = BaseKinematics(model)
    palm_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    mujoco.mj_kinematics(model, data)
    rot0, pos0 = data.xmat[palm_body].reshape(3, 3).copy(), data.xpos[palm_body].copy()
    points = HandKinematics(hammer).palm_points
    q, w = np.zeros(6), np.array([-0.3, 0.4])
    q[3:5] = (0.1, -0.2)
    data.qpos[:4] = (*q[3:5], *w)
    mujoco.mj_kinematics(model, data)
    rot, pos = data.xmat[palm_body].reshape(3, 3), data.xpos[palm_body]
    expected = (points - pos0) @ rot0 @ rot.T + pos
    np.testing.assert_allclose(base.transform_points(q, points, w), expected, atol=1e-12)


def test_the_base_and_wrist_fit_recovers_a_reachable_hammer_pose_and_clamps(hammer):
    base = BaseKinematics(hammer.model)
    palm = HandKinematics(hammer).palm_points
    q, w = np.zeros(6), np.array([-0.1, -0.4])
    q[3:5] = (0.12, -0.25)
    fit = align_base(base.transform_points(q, palm, w), palm, base)
    np.testing.assert_allclose(fit.base.q, q, atol=1e-4)
    np.testing.assert_allclose(fit.base.wrist, w, atol=1e-3)
    assert not fit.base.clamped
    # A hand turned further than the wrist goes: the fit stops at the wrist's limit.
    far = base.transform_points(q, palm, np.array([0.0, -1.2]))
    fit = align_base(far, palm, base)
    assert fit.base.clamped and fit.base.wrist[1] == pytest.approx(base.wrist.lower[1])


def test_the_plan_swings_the_face_through_the_nail(hammer):
    demo = HammerDemonstrator(hammer, config=HammerSyntheticConfig(perception_error_m=0.0))
    state = hammer.sample_initial_state(np.random.default_rng(2))
    plan = demo.plan(state, np.random.default_rng(0))
    arm = np.array([3, 4, 6, 7])
    poses = [pose[arm] for _, pose in plan.waypoints]
    drawn, through = poses[5], poses[6]
    cfg = demo.config
    np.testing.assert_allclose(plan.nail, demo.nail_head(state["board_pos"]))
    # The draw-back puts the face before the nail's head; the swing carries it into the
    # nail's line, as far as the wrist and shoulder go.
    np.testing.assert_allclose(demo.tool(drawn), plan.nail - cfg.draw_back_m * NAIL_AXIS,
                               atol=0.005)
    swing = demo.tool(through) - plan.nail
    assert swing @ NAIL_AXIS > 0.08 and np.linalg.norm(swing - (swing @ NAIL_AXIS) * NAIL_AXIS) < 0.02
    assert len(plan.waypoints) == 5 + 2 * cfg.strikes


def test_hammer_settings_are_checked(hammer):
    with pytest.raises(ConfigError, match=r"HammerSyntheticConfig.strikes must be in \[1, 20\], "
                       "got 0") as bad:
        HammerSyntheticConfig(strikes=0)
    assert bad.value.field == "strikes"
    with pytest.raises(ConfigError, match=r"HammerEnergyConfig.grip_force_n must be in "
                       r"\(0.0, 1000.0\], got 0.0"):
        HammerEnergyConfig(grip_force_n=0.0)
    with pytest.raises(ConfigError, match=r"grasp_ramp_m .*\(0.03, 0.06\)") as bad:
        HammerEnergyConfig(grasp_ramp_m=(0.03, 0.06))
    assert bad.value.field == "grasp_ramp_m"
    with pytest.raises(ValueError, match="demonstrates hammer, not 'door'"):
        HammerDemonstrator(load("door"))


def _state_on_the_handle(hammer, steps_after_closed: int = 3):
    """The session's simulation with the quiet demonstrator's hand closed on the handle."""
    demo = HammerDemonstrator(hammer, config=QUIET, seed=0)
    state = hammer.sample_initial_state(np.random.default_rng(1))
    sim = Simulation(hammer)
    sim.reset(state)
    rt = OnlineRetargeter(hammer, sim, config=RetargetConfig(pso_enabled=False))
    plan = demo.plan(state, np.random.default_rng(np.random.SeedSequence([0, 13])))
    closed = plan.closure_times[2]
    for frame in demo.episode(state, steps=int(closed * 100) + steps_after_closed, seed=0):
        action, _ = rt.step(frame)
        rt.control.apply(sim, action)
    return sim, rt, state


def test_hammer_energy_prefers_a_grip_on_the_handle_to_an_open_hand_away(hammer):
    sim = Simulation(hammer)
    sim.reset(hammer.sample_initial_state(np.random.default_rng(1)))
    rt0 = OnlineRetargeter(hammer, sim, config=RetargetConfig(pso_enabled=False))
    pso = GraspPSO(hammer, sim, rt0.control, PSOConfig(threads=1))
    try:
        away = pso.evaluate(sim, np.zeros(sim.model.nu), np.zeros(sim.model.nu),
                            np.zeros((1, len(pso.searched))))[0]
        assert not pso.active(sim)
        held_sim, rt, _ = _state_on_the_handle(hammer)
        pso_held = GraspPSO(hammer, held_sim, rt.control, PSOConfig(threads=1))
        try:
            assert pso_held.active(held_sim)
            action, _ = rt.step(None)
            held = pso_held.evaluate(held_sim, rt.q_target, action,
                                     np.zeros((1, len(pso_held.searched))))[0]
        finally:
            pso_held.close()
            rt.close()
    finally:
        pso.close()
        rt0.close()
    assert held < away


def test_hammer_energy_terms_reward_driving_the_nail_and_seating_and_punish_slip(hammer):
    sim, rt, _ = _state_on_the_handle(hammer)
    rt.close()
    model, data = sim.model, sim.data
    energy = HammerEnergy(hammer, model, PSOConfig())
    cfg = energy.hammer
    gaps = energy.finger_gaps(data, energy.anchor(data))
    assert gaps.shape == (5,) and np.all(gaps < 0.05)  # fingers round the handle
    distance, nail = energy.snapshot(model, data)
    still = energy.components(model, data, gaps, (distance, nail))
    assert still["readiness"] > 0 and still["contact"] < 0
    assert still["progress"] == 0.0 and still["seat"] == 0.0
    # The nail 2 mm further in than at the snapshot: two units of progress.
    driven = energy.components(model, data, gaps, (distance, nail - 0.002))
    assert driven["progress"] == pytest.approx(-0.002 / cfg.progress_m)
    # The handle 5 mm nearer the palm than before: one unit of seating; further: the opposite.
    seated = energy.components(model, data, gaps, (distance + 0.005, nail))
    assert seated["seat"] == pytest.approx(-1.0)
    e = [energy.task_energy(model, data, gaps, before)
         for before in ((distance, nail), (distance, nail - 0.002), (distance + 0.005, nail))]
    assert e[1] < e[0] and e[2] < e[0]
    # The hammer knocked out of the palm's motion: slip, and a higher energy.
    free = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "OBJTx")]
    data.qvel[free:free + 6] += (0.0, 0.0, 0.3, 2.0, 0.0, 0.0)
    mujoco.mj_forward(model, data)
    slipping = energy.components(model, data, gaps, (distance, nail))
    assert slipping["slip"] > still["slip"] + 1.0
    assert energy.task_energy(model, data, gaps, (distance, nail)) > e[0]
