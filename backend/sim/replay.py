"""Open-loop replay of recorded actions from a demo's initial state in our simulator."""

from __future__ import annotations

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.rollout import Rollout
from backend.sim.tasks import Task


def replay(task: Task, demo: Trajectory, sim: Simulation | None = None) -> Trajectory:
    """Re-simulate `demo`'s actions from its init_state; returns the replayed trajectory
    (observations, rewards, goals, qpos, qvel as our simulator produces them)."""
    if not demo.init_state:
        raise ValueError("demo has no init_state; it cannot be replayed")
    episode = Rollout(sim or Simulation(task), demo.init_state)
    for action in demo.actions:
        episode.step(action)
    return episode.trajectory()
