"""The one container of arrays for an episode: sampler output, stored demonstration, import/export unit.

A `Trajectory` is what the sampler produces, what the store saves, what the DAPG/NPZ/JSON
importers build and what the learners consume. Arrays are numpy, time-major. Once built (and
validated) a trajectory is immutable: its fields cannot be reassigned and its arrays are
read-only, so no consumer can change a demo another one is reading; `with_arrays` makes a
changed copy (validated again). This module must not import torch, MuJoCo, FastAPI or the
store.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

# Arrays with one row per control step (length T). Optional ones may be None.
STEP_ARRAYS = ("observations", "actions", "rewards", "goal_achieved", "qpos", "qvel",
               "keypoints", "pso_active")
REQUIRED_ARRAYS = ("observations", "actions", "rewards")


class TrajectoryError(ValueError):
    """A trajectory's arrays are inconsistent (shape, length, non-finite values)."""


@dataclass(frozen=True)
class Trajectory:
    """One episode of a task, time-major.

    observations[t] is the observation before actions[t]; rewards[t] and goal_achieved[t] are
    what the environment returned for actions[t]. `final_observation` (optional) is the
    observation after the last action, needed for s' of the last step (AIRL's shaping term).
    """

    task: str
    observations: np.ndarray  # (T, obs_dim) float64
    actions: np.ndarray  # (T, act_dim) float64, as commanded (may exceed [-1, 1] in human data)
    rewards: np.ndarray  # (T,) float64, the task's dense (DAPG) reward
    goal_achieved: np.ndarray | None = None  # (T,) bool, per-step task goal
    qpos: np.ndarray | None = None  # (T, nq) MuJoCo joint positions before each action
    qvel: np.ndarray | None = None  # (T, nv) MuJoCo joint velocities before each action
    keypoints: np.ndarray | None = None  # (T, 21, 3) raw human keypoints, metres
    pso_active: np.ndarray | None = None  # (T,) bool, PSO refined this step's action
    init_state: dict[str, np.ndarray] = field(default_factory=dict)  # DAPG init_state_dict
    final_observation: np.ndarray | None = None  # (obs_dim,)

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)  # frozen: only here, before validation

        put("observations", np.asarray(self.observations, dtype=np.float64))
        put("actions", np.asarray(self.actions, dtype=np.float64))
        put("rewards", np.asarray(self.rewards, dtype=np.float64).reshape(-1))
        if self.goal_achieved is not None:
            put("goal_achieved", np.asarray(self.goal_achieved, dtype=bool).reshape(-1))
        if self.pso_active is not None:
            put("pso_active", np.asarray(self.pso_active, dtype=bool).reshape(-1))
        for name in ("qpos", "qvel", "keypoints", "final_observation"):
            value = getattr(self, name)
            if value is not None:
                put(name, np.asarray(value, dtype=np.float64))
        put("init_state", {k: np.asarray(v, dtype=np.float64) for k, v in self.init_state.items()})
        self.validate()
        for value in (*self.arrays().values(), *self.init_state.values()):
            value.flags.writeable = False

    def with_arrays(self, **changes: Any) -> Trajectory:
        """A copy with some fields replaced (validated like a new trajectory)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise TrajectoryError naming the bad array if shapes or values are inconsistent."""
        if self.observations.ndim != 2:
            raise TrajectoryError(
                f"observations must be 2-d (T, obs_dim), got shape {self.observations.shape}")
        if self.actions.ndim != 2:
            raise TrajectoryError(
                f"actions must be 2-d (T, act_dim), got shape {self.actions.shape}")
        length = self.observations.shape[0]
        if length == 0:
            raise TrajectoryError("trajectory is empty (0 steps)")
        for name in STEP_ARRAYS:
            value = getattr(self, name)
            if value is not None and value.shape[0] != length:
                raise TrajectoryError(
                    f"{name} has {value.shape[0]} rows but observations has {length}")
        if self.keypoints is not None and self.keypoints.shape[1:] != (21, 3):
            raise TrajectoryError(
                f"keypoints must have shape (T, 21, 3), got {self.keypoints.shape}")
        for name in ("observations", "actions", "rewards"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise TrajectoryError(f"{name} contains NaN or infinite values")
        if (self.final_observation is not None
                and self.final_observation.shape != (self.observations.shape[1],)):
            raise TrajectoryError(
                f"final_observation must have shape ({self.observations.shape[1]},), "
                f"got {self.final_observation.shape}")

    # ------------------------------------------------------------------ views
    @property
    def length(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def score(self) -> float:
        """Undiscounted return under the stored (true) reward."""
        return float(self.rewards.sum())

    @property
    def success_steps(self) -> int:
        """Number of steps on which the task's goal was achieved (0 if unknown)."""
        return 0 if self.goal_achieved is None else int(self.goal_achieved.sum())

    def next_observations(self) -> np.ndarray:
        """s' for every step, shape (T, obs_dim); the last row is final_observation if known,
        else a copy of the last observation."""
        last = self.final_observation if self.final_observation is not None else self.observations[-1]
        return np.concatenate([self.observations[1:], last[None]], axis=0)

    def arrays(self) -> dict[str, np.ndarray]:
        """All present arrays, by name (init_state entries prefixed `init_state/`)."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            if f.name in ("task", "init_state"):
                continue
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = value
        for key, value in self.init_state.items():
            out[f"init_state/{key}"] = value
        return out

    @classmethod
    def from_arrays(cls, task: str, arrays: dict[str, Any]) -> Trajectory:
        """Inverse of `arrays()`; unknown keys raise TrajectoryError naming them."""
        known = {f.name for f in fields(cls)} - {"task", "init_state"}
        init_state: dict[str, np.ndarray] = {}
        kwargs: dict[str, Any] = {}
        for key, value in arrays.items():
            if key.startswith("init_state/"):
                init_state[key.split("/", 1)[1]] = np.asarray(value)
            elif key in known:
                kwargs[key] = np.asarray(value)
            else:
                raise TrajectoryError(f"unknown trajectory array {key!r}")
        missing = [k for k in REQUIRED_ARRAYS if k not in kwargs]
        if missing:
            raise TrajectoryError(f"missing required array(s): {', '.join(missing)}")
        return cls(task=task, init_state=init_state, **kwargs)

    def slice(self, start: int, stop: int) -> Trajectory:
        """Steps [start, stop) as a new trajectory (init_state kept as is)."""
        kwargs = {}
        for name in STEP_ARRAYS:
            value = getattr(self, name)
            kwargs[name] = None if value is None else value[start:stop].copy()
        final = self.final_observation if stop >= self.length else self.observations[stop]
        return Trajectory(task=self.task, init_state=dict(self.init_state),
                          final_observation=None if final is None else final.copy(), **kwargs)
