"""Open-loop replay of recorded actions from a demo's initial state in our simulator."""

from __future__ import annotations

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.tasks import Task


def replay(task: Task, demo: Trajectory, sim: Simulation | None = None) -> Trajectory:
    """Re-simulate `demo`'s actions from its init_state; returns the replayed trajectory
    (observations, rewards, goals, qpos, qvel as our simulator produces them)."""
    if not demo.init_state:
        raise ValueError("demo has no init_state; it cannot be replayed")
    sim = sim or Simulation(task)
    obs = sim.reset(demo.init_state)
    n = demo.length
    observations = np.empty((n, task.obs_dim))
    rewards = np.empty(n)
    goals = np.empty(n, dtype=bool)
    qpos = np.empty((n, sim.model.nq))
    qvel = np.empty((n, sim.model.nv))
    for t, action in enumerate(demo.actions):
        observations[t], qpos[t], qvel[t] = obs, sim.data.qpos, sim.data.qvel
        obs, rewards[t], goals[t] = sim.step(action)
    return Trajectory(task=task.name, observations=observations, actions=demo.actions.copy(),
                      rewards=rewards, goal_achieved=goals, qpos=qpos, qvel=qvel,
                      init_state=dict(demo.init_state), final_observation=obs)
