"""pen through the retargeter: the fixed wrist mount, the synthetic demonstrator's plan, the
pen PSO energy's terms and `dexstudio retarget --task pen`. Its episode with PSO, its tracker
frames, the studio's live keypoint stream and `dexstudio demonstrate --task pen` are in
test_retarget_episode.py's per-task tests."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from backend.cli import main
from backend.retarget.alignment import BaseKinematics, rotation_exp
from backend.retarget.energies import PenEnergy
from backend.retarget.ik import HandKinematics
from backend.retarget.pen_gait import GAIT, KNOTS, goal_euler, joints_at
from backend.retarget.pso import PSOConfig
from backend.retarget.sources import write_jsonl
from backend.retarget.synthetic_pen import PenDemonstrator, PenSyntheticConfig
from backend.retarget.task_registry import make_demonstrator, retarget_task
from backend.retarget.wrist_mount import WristMount, hand_mount
from backend.sim.env import Simulation
from backend.sim.tasks import _euler2quat, load
from backend.store import Store


@pytest.fixture(scope="module")
def pen():
    return load("pen")


# ---------------------------------------------------------------------- the wrist mount
def test_each_task_gets_its_hand_mount(pen):
    assert isinstance(hand_mount(pen.model), WristMount)
    for name in ("relocate", "door"):
        assert isinstance(hand_mount(load(name).model), BaseKinematics)
    with pytest.raises(ValueError, match=r"base joints.*ARTx"):
        WristMount(load("relocate").model)


def test_wrist_mount_points_the_hand_as_mujoco_does(pen):
    """transform_points of the rest hand = MuJoCo's forward kinematics with the wrist bent,
    and inverse recovers the joints from the palm's rotation."""
    mount = WristMount(pen.model)
    data = mujoco.MjData(pen.model)
    bodies = [mujoco.mj_name2id(pen.model, mujoco.mjtObj.mjOBJ_BODY, n)
              for n in ("palm", "ffdistal", "thdistal", "lfmiddle")]
    mujoco.mj_kinematics(pen.model, data)
    rest = data.xpos[bodies].copy()
    wrist = [pen.model.jnt_qposadr[mujoco.mj_name2id(pen.model, mujoco.mjtObj.mjOBJ_JOINT, n)]
             for n in ("WRJ1", "WRJ0")]
    for q in ([0.1, -0.5], [-0.4, 0.3], [0.17, 0.6]):
        data.qpos[:] = 0.0
        data.qpos[wrist] = q
        mujoco.mj_kinematics(pen.model, data)
        np.testing.assert_allclose(mount.transform_points(np.array(q), rest), data.xpos[bodies],
                                   atol=1e-9)
        np.testing.assert_allclose(mount.inverse(mount.rotation(np.array(q))), q, atol=1e-9)


def test_wrist_alignment_drops_the_twist_and_clamps(pen):
    mount = WristMount(pen.model)
    fingers = mount.frame[:, 2]  # along the fingers: a twist the wrist cannot make
    twisted = mount.rotation(np.array([0.1, -0.2])) @ rotation_exp(0.4 * fingers)
    np.testing.assert_allclose(mount.inverse(twisted), [0.1, -0.2], atol=1e-9)
    palm = HandKinematics(pen).palm_points
    far = mount.align(mount.rotation(np.array([0.0, -1.2])), palm.mean(axis=0), palm)
    assert far.base.clamped and far.base.q[1] == pytest.approx(mount.lower[1])


# ---------------------------------------------------------------------- the gait, the demonstrator
def test_gait_interpolates_its_knots_and_holds_the_last(pen):
    euler = np.array([0.3, -0.6])
    at = lambda k: GAIT[k, :, 0] + GAIT[k, :, 1] * euler[0] + GAIT[k, :, 2] * euler[1]  # noqa: E731
    np.testing.assert_allclose(joints_at(GAIT, euler, KNOTS[3] * 0.01), at(3))
    middle = 0.5 * (KNOTS[3] + KNOTS[4]) * 0.01
    np.testing.assert_allclose(joints_at(GAIT, euler, middle), 0.5 * (at(3) + at(4)))
    np.testing.assert_allclose(joints_at(GAIT, euler, 5.0), at(len(KNOTS) - 1))
    for ex, ey in ((0.3, -0.6), (-0.9, 0.2), (0.0, 0.99)):
        quat = _euler2quat(np.array([ex, ey, 0.0]))  # how the task samples its goals
        np.testing.assert_allclose(goal_euler(quat), [ex, ey], atol=1e-9)


def test_pen_demonstrator_bends_the_wrist_and_curls_the_fingers(pen):
    demo = make_demonstrator(pen, seed=3)
    assert isinstance(demo, PenDemonstrator)
    state = pen.sample_initial_state(np.random.default_rng(4))
    plan = demo.plan(state, np.random.default_rng(0))
    wrist0, fingers0 = demo.intent(plan, 0.0)
    wrist1, fingers1 = demo.intent(plan, 0.8)
    assert np.abs(wrist1 - wrist0).max() > 0.05 and np.abs(fingers1 - fingers0).max() > 0.5


def test_a_misjudged_goal_changes_the_gait(pen):
    state = pen.sample_initial_state(np.random.default_rng(1))
    exact = PenDemonstrator(pen, config=PenSyntheticConfig(orientation_error_rad=0.0), seed=0)
    sloppy = PenDemonstrator(pen, config=PenSyntheticConfig(orientation_error_rad=0.3), seed=0)
    plan_exact = exact.plan(state, np.random.default_rng(5))
    plan_sloppy = sloppy.plan(state, np.random.default_rng(5))
    np.testing.assert_allclose(plan_exact.euler, goal_euler(state["desired_orien"]))
    assert np.abs(plan_sloppy.euler - plan_exact.euler).max() > 0.01


# ---------------------------------------------------------------------- the energy
@pytest.fixture()
def energy(pen):
    sim = Simulation(pen)
    sim.reset(pen.sample_initial_state(np.random.default_rng(0)))
    return PenEnergy(pen, sim.model, PSOConfig()), sim


def _set_pen(energy, sim, *, offset=(0.0, 0.0, 0.0), rotation=None, spin=None):
    """Move the pen's joints (3 slides, 3 hinges) and recompute; `offset` and `spin` (ω)
    in world."""
    e, data = energy, sim.data
    joints = [mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_JOINT, n)
              for n in ("OBJTx", "OBJTy", "OBJTz", "OBJRx", "OBJRy", "OBJRz")]
    qpos = sim.model.jnt_qposadr[joints]
    dof = sim.model.jnt_dofadr[joints]
    data.qpos[qpos] = 0.0
    mujoco.mj_kinematics(sim.model, data)
    slides = np.column_stack([data.xaxis[j] for j in joints[:3]])  # world axes of the slides
    data.qpos[qpos[:3]] = np.linalg.solve(slides, np.asarray(offset, dtype=float))
    if rotation is not None:
        data.qpos[qpos[3:]] = rotation
    if spin is not None:  # ω in world: the hinges' world axes times their rates
        hinges = np.column_stack([data.xaxis[j] for j in joints[3:]])
        data.qvel[dof[3:]] = np.linalg.solve(hinges, np.asarray(spin, dtype=float))
    mujoco.mj_forward(sim.model, data)
    return e


def test_pen_energy_rewards_turning_toward_the_goal(energy):
    e, sim = energy
    before = e.snapshot(sim.model, sim.data)
    best, best_s = None, -np.inf
    for axis in range(3):  # find a small rotation that brings the pen nearer its goal
        for sign in (-1.0, 1.0):
            rotation = np.zeros(3)
            rotation[axis] = 0.2 * sign
            _set_pen(e, sim, rotation=rotation)
            if e.similarity(sim.data) > best_s:
                best, best_s = rotation, e.similarity(sim.data)
    _set_pen(e, sim, rotation=best)
    toward = e.components(sim.model, sim.data, np.zeros(5), before)
    _set_pen(e, sim, rotation=-best)
    away = e.components(sim.model, sim.data, np.zeros(5), before)
    assert toward["orient"] < 0 and toward["orient"] < away["orient"]
    assert toward["orient"] == pytest.approx(-(best_s - before[0]) / e.pen.orient_per)


def test_pen_energy_turn_rate_follows_the_spin(energy):
    e, sim = energy
    o = sim.data.site_xpos[e.top] - sim.data.site_xpos[e.bottom]
    d = sim.data.site_xpos[e.tar_top] - sim.data.site_xpos[e.tar_bottom]
    axis = np.cross(o, d)
    axis /= np.linalg.norm(axis)
    _set_pen(e, sim, spin=2.0 * axis)
    assert e.turn_rate(sim.model, sim.data) > 0.5
    _set_pen(e, sim, spin=-2.0 * axis)
    assert e.turn_rate(sim.model, sim.data) < -0.5


def test_pen_energy_punishes_a_pen_leaving_the_hand(energy):
    e, sim = energy
    before = e.snapshot(sim.model, sim.data)
    held = e.task_energy(sim.model, sim.data, np.zeros(5), before)
    held_terms = e.components(sim.model, sim.data, np.zeros(5), before)
    assert held_terms["hold"] == 0.0 and held_terms["drop"] == 0.0 and e.active(sim.data)
    _set_pen(e, sim, offset=(0.0, 0.0, -0.09))  # sunk 9 cm: falling through the hand
    sunk = e.components(sim.model, sim.data, np.zeros(5), before)
    assert sunk["drop"] == pytest.approx((0.09 - e.pen.drop_depth_m) / 0.01, abs=0.1)
    assert sunk["hold"] == pytest.approx((0.09 - e.pen.hold_radius_m) / 0.01, abs=0.1)
    assert e.task_energy(sim.model, sim.data, np.zeros(5), before) > held + 5
    assert not e.active(sim.data)  # beyond the success radius: lost, PSO stops


def test_pen_is_registered_and_unknown_tasks_are_refused():
    entry = retarget_task("pen")
    assert entry.energy is PenEnergy and entry.demonstrator is PenDemonstrator
    with pytest.raises(KeyError, match=r"juggle.*supported: relocate, door.*pen"):
        retarget_task("juggle")


# ---------------------------------------------------------------------- CLI
def test_retarget_a_pen_recording(tmp_path, capsys, pen):
    demo = PenDemonstrator(pen, seed=4)
    state = pen.sample_initial_state(np.random.default_rng(9))
    path = tmp_path / "pen.jsonl"
    write_jsonl(path, demo.episode(state, steps=30, seed=1), init_state=state)
    db = tmp_path / "demos.sqlite"
    assert main(["retarget", str(path), "--db", str(db), "--task", "pen", "--pso", "off"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] == 30 and result["pso"] is False
    traj = Store.open(db).demos.load(result["id"])
    np.testing.assert_allclose(traj.init_state["desired_orien"], state["desired_orien"])
