"""The velocity-control MDP (thesis 5.1): velocity servos, the hand's joint velocities in the
observation, and the retargeter's control modes bound to the MDP of their name."""

from __future__ import annotations

import numpy as np
import pytest

from backend.retarget.control import make_control
from backend.sim.env import Simulation
from backend.sim.rollout import initial_state
from backend.sim.tasks import load, task_names


@pytest.mark.parametrize("name", task_names())
def test_the_observation_is_v1_then_the_hand_joint_velocities(name):
    position, velocity = load(name), load(name, control="velocity")
    assert velocity.obs_dim == position.obs_dim + 24 and velocity.act_dim == position.act_dim
    covered = np.zeros(velocity.obs_dim, dtype=int)
    for part in velocity.obs_fields.values():
        covered[part] += 1
    assert covered.tolist() == [1] * velocity.obs_dim  # the fields still tile it
    sim = Simulation(velocity)
    sim.reset(initial_state(velocity, 3))
    rng = np.random.default_rng(0)
    for _ in range(5):
        sim.apply(rng.uniform(-1, 1, velocity.act_dim))
    obs = sim.observe()
    # The position MDP's observation of the same simulation is the first part.
    np.testing.assert_array_equal(obs[:position.obs_dim], position.observe(sim.model, sim.data))
    hand = sim.data.qvel[velocity.hand_dofs]
    np.testing.assert_array_equal(obs[velocity.obs_fields["hand_qvel"]], hand)
    assert np.abs(hand).max() > 0.1  # the hand moved: the columns are not a constant


def test_an_action_asks_for_a_joint_velocity():
    """Action ±a on a free joint (index-finger abduction, away from its limits) settles at
    ±a·v_max less the share its passive damping takes (steady state of kv·(ctrl − q̇) =
    damping·q̇; the ± difference cancels gravity), where position control holds a position."""
    task = load("relocate", control="velocity")
    col = [task.model.actuator(i).name for i in range(task.act_dim)].index("A_FFJ3")
    dof = task.model.jnt_dofadr[task.model.actuator_trnid[col, 0]]
    speeds = []
    for sign in (1.0, -1.0):
        sim = Simulation(task)
        sim.reset(initial_state(task, 0))
        action = np.zeros(task.act_dim)
        action[col] = sign * 0.05  # 0.4 rad/s for 30 ms: far from the ±0.44 rad limits
        for _ in range(3):
            sim.apply(action)
        speeds.append(sim.data.qvel[dof])
    v_max, kv = task.act_rng[col], task.velocity_kv[col]
    assert v_max == pytest.approx(8.0) and task.act_mean[col] == 0.0
    steady = 0.05 * v_max / (1.0 + task.model.dof_damping[dof] / kv)
    assert (speeds[0] - speeds[1]) / 2 == pytest.approx(steady, rel=0.1)


def test_control_modes_drive_the_mdp_of_their_name():
    for mode, other in (("position", "velocity"), ("velocity", "position")):
        control = make_control(mode)
        with pytest.raises(ValueError, match=f"control={mode!r}"):
            control.configure(Simulation(load("relocate", control=other)))
        control.configure(Simulation(load("relocate", control=mode)))


def test_bad_control_is_named():
    with pytest.raises(ValueError, match="control"):
        load("relocate", control="torque")
