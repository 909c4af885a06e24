"""door through the retargeter: the synthetic demonstrator's frames and the door PSO energy
(its episode with PSO, the studio's live keypoint stream and `dexstudio demonstrate --task
door` are in test_retarget_episode.py, per task)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.core.settings_model import ConfigError
from backend.retarget.alignment import BaseKinematics, rotation_exp, rotation_log
from backend.retarget.energies import DoorEnergyConfig
from backend.retarget.ik import HandKinematics
from backend.retarget.pso import GraspPSO, PSOConfig, flexion_actuators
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


def test_partial_base_fit_minimises_its_cost_on_an_unreachable_pose(door):
    """A pose the 4-joint base cannot reach: the fit is where its weighted cost stops falling
    (finite-difference gradient ≈ 0), and a warm start from a nearby frame's result gets
    there in one step to within a milliradian."""
    base = BaseKinematics(door.model)
    anchor = HandKinematics(door).palm_points.mean(axis=0)
    rng = np.random.default_rng(3)
    local = base.R0.T @ (anchor - base.p0)

    def cost(q, rot, pos):
        r, p = base.forward(q)
        e = np.concatenate([(p + r @ local - pos - rot @ local) / base.FIT_POSITION_M,
                            rotation_log(rot.T @ r) / base.FIT_ROTATION_RAD])
        return float(e @ e)

    for _ in range(4):
        q_true = np.array([0.0, 0.0, 0.2, 0.1, -0.2, 0.6])
        rot, pos = base.forward(q_true)
        pos = pos + rng.uniform(-0.08, 0.08, 3)  # sideways: no slide reaches it
        rot = rot @ rotation_exp(rng.normal(0.0, 0.1, 3))
        q = base.inverse(rot, pos, anchor=anchor)
        assert cost(q, rot, pos) > 1e-3  # really unreachable
        for c in np.flatnonzero(base.present):
            step = np.zeros(6)
            step[c] = 1e-6
            slope = (cost(q + step, rot, pos) - cost(q - step, rot, pos)) / 2e-6
            assert abs(slope) < 1e-4, (c, slope)
        rot2 = rot @ rotation_exp(np.array([0.0, 0.0, 0.01]))  # the next frame, 10 mrad on
        warm = base.inverse(rot2, pos + 0.002, anchor=anchor, start=q)
        np.testing.assert_allclose(warm, base.inverse(rot2, pos + 0.002, anchor=anchor),
                                   atol=1e-3)



def test_partial_base_warm_start_recovers_from_a_jump(door):
    """Tracking lost and found (the hand reappears elsewhere) or a glitched frame: a warm start
    from far off must not settle on the same rotation 2π away or another local minimum."""
    base = BaseKinematics(door.model)
    anchor = HandKinematics(door).palm_points.mean(axis=0)
    rng = np.random.default_rng(0)
    for _ in range(40):
        q_a, q_b = rng.uniform(base.lower, base.upper), rng.uniform(base.lower, base.upper)
        before = base.inverse(*base.forward(q_a), anchor=anchor)
        cold = base.inverse(*base.forward(q_b), anchor=anchor)
        q = before
        for _ in range(5):  # the hand held still at its new pose for a few frames
            q = base.inverse(*base.forward(q_b), anchor=anchor, start=q)
        np.testing.assert_allclose(q, cold, atol=1e-3)
    wrapped = cold.copy()
    wrapped[3:] += 2.0 * np.pi  # a start one turn off: the same rotation, wrapped back
    np.testing.assert_allclose(base.inverse(*base.forward(q_b), anchor=anchor, start=wrapped),
                               cold, atol=1e-6)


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
        # The closure gate: on the handle with the tracked hand closed PSO runs; the same
        # state with the hand opening (letting go of the pull) it does not.
        assert pso.active(sim, rt.q_target)
        opening = rt.q_target.copy()
        opening[flexion_actuators(sim.model)] = 0.3
        assert not pso.active(sim, opening)
        pso.energy.min_closure_rad = 0.0  # no gate: the proximity rule alone
        assert pso.active(sim, opening)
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


def _ideal_door_episodes(door, scenes: range, **config) -> list[tuple[float, bool]]:
    """(hinge angle at the end, success) of door episodes: a synthetic demonstrator without
    any of its imperfections, through the whole tracker path (calibration, alignment, IK,
    control; PSO off), the benchmark's scenes of seed 0, a fresh simulation each."""
    from backend.retarget.calibration import calibrate
    from backend.retarget.retargeter import run_episode
    from backend.sim.rollout import initial_state

    ideal = DoorSyntheticConfig(noise_mm=0.0, occlusion_error_mm=0.0, hand_size_range=(1.0, 1.0),
                                bone_jitter=0.0, closure_margin_std_mm=0.0,
                                finger_margin_std_mm=0.0, duration_jitter=0.0,
                                closure_timing_jitter_s=0.0, latency_s=0.0,
                                perception_error_m=0.0, **config)
    rest = HandKinematics(door).rest
    out = []
    for scene in scenes:
        demo = DoorDemonstrator(door, config=ideal, seed=scene)
        sim = Simulation(door)
        rt = OnlineRetargeter(door, sim, config=RetargetConfig(pso_enabled=False),
                              calibration=calibrate(demo.neutral_capture(seed=scene), rest),
                              workspace=demo.workspace)
        state = initial_state(door, 0, scene)
        try:
            _, stats = run_episode(rt, demo.episode(state, steps=door.config.horizon,
                                                    seed=scene), state)
        finally:
            rt.close()
        hinge = sim.model.jnt_qposadr[sim.model.joint("door_hinge").id]
        out.append((float(sim.data.qpos[hinge]), stats.success))
    return out


def test_the_door_demonstrator_lets_go_and_the_door_swings_open(door):
    # Held all the way, the door stops where the arm's reach ends, short of the 1.35 rad
    # success needs; let go half-way through the pull, it swings on to its stop. Contact
    # outcomes are chaotic (a scene flips with any change upstream), so: most of 6 scenes
    # (the held door's largest angle was 1.18 rad).
    held = _ideal_door_episodes(door, range(6), release_frac=1.0)
    flung = _ideal_door_episodes(door, range(6))
    assert not any(ok for _, ok in held) and max(h for h, _ in held) < 1.35, held
    # Measured: 5 of 6 at the stop (1.55 rad), 3 of them in time for success; the margin is
    # for floating-point differences between CPUs, which chaotic contacts amplify.
    assert sum(h > 1.45 for h, _ in flung) >= 3 and sum(ok for _, ok in flung) >= 1, flung


def test_the_door_demonstrators_hand_opens_and_draws_back_after_letting_go(door):
    demo = DoorDemonstrator(door, seed=0)
    plan = demo.plan(door.sample_initial_state(np.random.default_rng(2)),
                     np.random.default_rng(3))
    let_go, opened, retracted = plan.release
    pull0, pull1 = plan.times[4:]
    assert let_go == pytest.approx(pull0 + 0.5 * (pull1 - pull0))
    holding, grip = demo.intent(plan, let_go)
    open_hand = demo.intent(plan, opened)[1]
    np.testing.assert_allclose(open_hand, demo.intent(plan, 0.0)[1])  # fully open again
    away = demo.intent(plan, retracted + 0.1)[0]
    assert np.linalg.norm(grip - open_hand) > 0.5
    # ARTz: the forearm slid back 0.3 m, or to the end of its range.
    assert away[2] == pytest.approx(max(demo.base.lower[2], holding[2] - 0.3))
    assert away[2] < holding[2] - 0.25
