"""One episode stepped in a `Simulation`, the same way in every loop that steps one: the
serial sampler, open-loop replay, the retargeter's offline episodes and the studio's policy
watch. The threaded sampler steps many simulations in lockstep through the tasks' MDP views
but seeds and records exactly as this does (tests compare the two bit for bit).

Seeding: episode `i` of seed `s` starts from `initial_state(task, s, i)`, the layout stream of
`episode_streams(s, i)` (`SeedSequence([s, i])` spawned into a layout and a noise stream), so
a seed names the same scene in the samplers, `dexstudio eval`, `dexstudio demonstrate`, the
studio's Reset and its policy watch.

A step records the observation and the simulator state (qpos, qvel) *before* the action, the
action, then the reward and goal of the state it leads to — what a `Trajectory` stores.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.tasks import Task


def episode_streams(seed: int, episode: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The (layout, noise) generators of episode `episode` of a call seeded `seed`."""
    layout, noise = np.random.SeedSequence([int(seed), int(episode)]).spawn(2)
    return np.random.default_rng(layout), np.random.default_rng(noise)


def initial_state(task: Task, seed: int, episode: int = 0) -> dict[str, np.ndarray]:
    """The initial state of episode `episode` of seed `seed` (see the module docstring)."""
    return task.sample_initial_state(episode_streams(seed, episode)[0])


class Rollout:
    """One episode being stepped: reset to `init_state`, then `step(action)` per control step.

    `record=False` keeps only the counters (goal steps, return) for loops that show an
    episode rather than store it. `apply` replaces the simulator's own action step (a control
    mode's, which clips and scales the same way with fewer numpy calls)."""

    def __init__(self, sim: Simulation, init_state: dict[str, Any], *, record: bool = True,
                 record_state: bool = True,
                 apply: Callable[[Simulation, np.ndarray], None] | None = None) -> None:
        self.sim, self.task = sim, sim.task
        self.init_state = dict(init_state)
        self._apply = apply or (lambda s, a: s.apply(a))
        self.record, self.record_state = record, record_state
        sim.reset(self.init_state)
        self.observation = sim.observe()
        self.t = 0
        self.goal = False
        self.goal_steps = 0
        self.return_ = 0.0
        self._rows: dict[str, list[Any]] = {k: [] for k in (
            "observations", "actions", "rewards", "goals", "qpos", "qvel")}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply one action; returns (next observation, reward, goal)."""
        sim = self.sim
        if self.record:
            rows = self._rows
            rows["observations"].append(np.array(self.observation, dtype=np.float64, copy=True))
            rows["actions"].append(np.array(action, dtype=np.float64, copy=True))
            if self.record_state:
                rows["qpos"].append(sim.data.qpos.copy())
                rows["qvel"].append(sim.data.qvel.copy())
        self._apply(sim, action)
        reward, goal = self.task.reward(sim.model, sim.data)
        self.observation = sim.observe()
        if self.record:
            self._rows["rewards"].append(reward)
            self._rows["goals"].append(goal)
        self.t += 1
        self.goal = bool(goal)
        self.goal_steps += int(goal)
        self.return_ += float(reward)
        return self.observation, reward, goal

    @property
    def success(self) -> bool:
        return self.task.config.succeeded(self.goal_steps)

    def trajectory(self, **extra: np.ndarray) -> Trajectory:
        """The recorded episode (extra per-step arrays, e.g. keypoints, alongside)."""
        if not self.record:
            raise RuntimeError("this rollout was not recorded")
        rows = self._rows
        n, obs_dim = self.t, self.task.obs_dim
        return Trajectory(
            task=self.task.name,
            observations=np.array(rows["observations"]).reshape(n, -1) if n else
            np.empty((0, obs_dim)),
            actions=np.array(rows["actions"]).reshape(n, -1) if n else
            np.empty((0, self.task.act_dim)),
            rewards=np.array(rows["rewards"], dtype=np.float64),
            goal_achieved=np.array(rows["goals"], dtype=bool),
            qpos=np.array(rows["qpos"]) if self.record_state and n else None,
            qvel=np.array(rows["qvel"]) if self.record_state and n else None,
            init_state=self.init_state, final_observation=self.observation, **extra)
