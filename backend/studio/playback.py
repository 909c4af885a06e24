"""Replaying stored demos, watching trained policies, and the learned-reward field, per session.

* `DemoPlayback` shows a stored demo in the session's scene: kinematic replay of the recorded
  qpos (scrub to any step, or play at the control rate). Demos without qpos (e.g. imported
  DAPG pickles) are first re-simulated from their initial state (`backend.sim.replay`).
* `PolicyWatch` runs a run's policy (mean action) in a simulation of the session's own,
  episode after episode from seeded initial states, counting successes.
* `reward_field_for_run` evaluates a run's learned reward on a 3-D grid of object positions
  around the target (the 3-D counterpart of the dashboard's heatmap; the rest of the state
  from the session's current observation) — or, when the reward network cannot be rebuilt,
  lays the stored reward-map grid out at the target's height.

Must not import FastAPI or viser.
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.env import Simulation
from backend.sim.rollout import Rollout, initial_state
from backend.sim.tasks import Task

log = logging.getLogger(__name__)

PolicyFn = Callable[[np.ndarray], np.ndarray]


class PlaybackError(ValueError):
    """A demo or run that cannot be shown (no initial state, no policy, wrong task)."""


class DemoPlayback:
    """Kinematic replay of one stored demo in a simulation (the session's)."""

    def __init__(self, task: Task, sim: Simulation, demo: Trajectory, *, demo_id: int) -> None:
        if demo.task != task.name:
            raise PlaybackError(f"demo {demo_id} is a {demo.task} demo, the scene shows {task.name}")
        if not demo.init_state:
            raise PlaybackError(f"demo {demo_id} has no initial state; it cannot be shown")
        self.task, self.sim, self.demo_id = task, sim, demo_id
        self.demo = demo
        qpos, qvel = demo.qpos, demo.qvel
        if qpos is None or qpos.shape[1] != sim.model.nq:
            from backend.sim.replay import replay

            log.info("demo %d has no usable qpos: re-simulating its actions", demo_id)
            replayed = replay(task, demo)
            qpos, qvel = replayed.qpos, replayed.qvel
            goals = replayed.goal_achieved
        else:
            goals = demo.goal_achieved
        assert qpos is not None
        self.qpos = qpos
        self.qvel = qvel if qvel is not None and qvel.shape[1] == sim.model.nv else None
        self.goals = (np.zeros(demo.length, dtype=bool) if goals is None
                      else np.asarray(goals, dtype=bool))
        self._goal_prefix = np.cumsum(self.goals)
        sim.reset(demo.init_state)  # the layout (object and target positions) of the demo
        self.index = 0
        self.playing = False

    @property
    def length(self) -> int:
        return int(self.qpos.shape[0])

    def seek(self, step: int) -> None:
        """Show step `step` (clamped to the demo)."""
        self.index = int(np.clip(step, 0, self.length - 1))
        data = self.sim.data
        data.qpos[:] = self.qpos[self.index]
        data.qvel[:] = 0.0 if self.qvel is None else self.qvel[self.index]
        mujoco.mj_forward(self.sim.model, data)

    def advance(self) -> None:
        """One step forward; stops playing at the end."""
        if self.index >= self.length - 1:
            self.playing = False
            return
        self.seek(self.index + 1)

    @property
    def goal(self) -> bool:
        return bool(self.goals[self.index])

    @property
    def success(self) -> bool:
        return self.task.config.succeeded(int(self._goal_prefix[self.index]))

    def status(self) -> dict[str, Any]:
        return {"demo_id": self.demo_id, "step": self.index, "length": self.length,
                "playing": self.playing, "goal": self.goal, "success": self.success}


class PolicyWatch:
    """A policy acting in its own simulation of the task, one seeded episode after another."""

    def __init__(self, task: Task, policy: PolicyFn, *, run_id: int, which: str,
                 seed: int = 0) -> None:
        self.task, self.policy, self.run_id, self.which = task, policy, run_id, which
        self.sim = Simulation(task)
        self.seed = int(seed)
        self.episodes = 0
        self.successes = 0
        self.playing = True
        self._reset()

    def _reset(self) -> None:
        # Episode k of the watch is episode k of its seed, as in the samplers.
        self.episode = Rollout(self.sim, initial_state(self.task, self.seed, self.episodes),
                               record=False)

    @property
    def t(self) -> int:
        return self.episode.t

    @property
    def goal(self) -> bool:
        return self.episode.goal

    @property
    def goal_steps(self) -> int:
        return self.episode.goal_steps

    def step(self) -> None:
        action = np.asarray(self.policy(self.episode.observation), dtype=np.float64).reshape(-1)
        if action.shape != (self.task.act_dim,) or not np.all(np.isfinite(action)):
            raise PlaybackError(f"policy of run {self.run_id} returned a bad action "
                                f"(shape {action.shape}, task needs ({self.task.act_dim},))")
        self.episode.step(action)
        if self.episode.t >= self.task.config.horizon:
            self.successes += int(self.success)
            self.episodes += 1
            self._reset()

    @property
    def success(self) -> bool:
        return self.task.config.succeeded(self.goal_steps)

    def close(self) -> None:
        self.playing = False

    def status(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "which": self.which, "episode": self.episodes + 1,
                "step": self.t, "episodes_done": self.episodes, "successes": self.successes,
                "playing": self.playing, "goal": self.goal, "success": self.success}


# ---------------------------------------------------------------------- runs
_POLICY_KINDS = {"final": "policy_final", "best": "policy_best", "latest": "policy_latest"}


def load_run_policy(store: Any, run_id: int, which: str = "final"
                    ) -> tuple[str, dict[str, Any], PolicyFn]:
    """(task name, the run's task settings, mean-action function) of a run's stored policy:
    the policy acts in the MDP of those settings (horizon, position or velocity actuators).

    The policy artifact goes through the same TorchScript conversion as
    `GET /api/runs/{id}/policy?format=torchscript`, and the scripted module is called on
    single observations.
    """
    import torch

    from backend.learn.export import policy_to_torchscript

    if which not in _POLICY_KINDS:
        raise PlaybackError(f"which must be one of {', '.join(_POLICY_KINDS)}, got {which!r}")
    run = store.runs.get(run_id)
    data, _meta, _iteration = store.runs.get_artifact(run_id, _POLICY_KINDS[which])
    module = torch.jit.load(io.BytesIO(policy_to_torchscript(data)), map_location="cpu")
    module.eval()

    def policy(observation: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)[None])
            return module(obs)[0].double().numpy()

    return run.task, dict(run.task_overrides), policy


def _grid_offsets(extent_xy: float, extent_z: float, n_xy: int, n_z: int) -> np.ndarray:
    xs = np.linspace(-extent_xy, extent_xy, n_xy)
    zs = np.linspace(-extent_z, extent_z, n_z)
    gx, gy, gz = np.meshgrid(xs, xs, zs, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)


def reward_field_for_run(store: Any, run_id: int, task: Task, sim: Simulation,
                         target: np.ndarray | None, *, extent_xy: float = 0.3,
                         extent_z: float = 0.15, n_xy: int = 15, n_z: int = 7
                         ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Points (N, 3), reward values (N,) and info of a run's learned reward near the target."""
    if task.name != "relocate" or target is None:
        raise PlaybackError("the learned-reward field is defined for relocate (object and "
                            f"target positions in the observation), not {task.name!r}")
    run = store.runs.get(run_id)
    if run.task != task.name:
        raise PlaybackError(f"run {run_id} learned a {run.task} reward; the scene shows {task.name}")
    reward_fn = _run_reward_function(store, run_id, task)
    if reward_fn is not None:
        from backend.learn.reward_maps import observations_for_offsets

        offsets = _grid_offsets(extent_xy, extent_z, n_xy, n_z)
        observations = observations_for_offsets(sim.observe(), offsets, hold_object=True)
        values = np.asarray(reward_fn(observations), dtype=np.float64).reshape(-1)
        return (np.asarray(target) + offsets, values,
                {"source": "reward_network", "points": len(values),
                 "min": float(values.min()), "max": float(values.max())})
    # Fallback: the stored 2-D map (xy grid at the target's height), laid out in 3-D.
    data, _meta, iteration = store.runs.get_artifact(run_id, "reward_map")
    body = json.loads(data)
    grid = body.get("heatmap", body)
    xs, ys = np.asarray(grid["x"], dtype=float), np.asarray(grid["y"], dtype=float)
    values = np.asarray(grid["values"], dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    offsets = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    flat = values.reshape(-1)
    return (np.asarray(target) + offsets, flat,
            {"source": "reward_map", "iteration": iteration, "points": len(flat),
             "min": float(np.nanmin(flat)), "max": float(np.nanmax(flat))})


def _run_reward_function(store: Any, run_id: int, task: Task
                         ) -> Callable[[np.ndarray], np.ndarray] | None:
    """The run's learned state reward g(s), rebuilt from its latest checkpoint; None when the
    run has no checkpoint or no learned reward (not AIRL)."""
    from backend.learn.airl import state_reward_fn
    from backend.learn.state import TrainingState
    from backend.learn.training import discriminator_from_state
    from backend.store import NotFound

    try:
        data, _meta, _iteration = store.runs.get_artifact(run_id, "checkpoint")
    except NotFound:
        return None
    state = TrainingState.from_bytes(data)
    discriminator = discriminator_from_state(state, task)
    return None if discriminator is None else state_reward_fn(discriminator)
