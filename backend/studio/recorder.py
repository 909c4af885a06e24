"""The episode recorder of a studio session: every control step, then save to the store or discard.

A recording holds everything DESIGN.md asks of a demonstration: task, demonstrator, input
source, control mode, PSO on/off and its settings, the initial state (DAPG `init_state_dict`,
taken when recording starts), and per step the observation and qpos/qvel *before* the action,
the action, reward and goal returned for it, the raw tracker keypoints the step used and
whether PSO refined it. `save(store)` turns it into a `Trajectory` + `DemoMeta` and stores both
in one transaction (`store.demos.add` is atomic), so a crash or a disconnect never leaves a
partial demo; until then the episode lives only in this object, and a client that goes away
loses only it.

Thread safety: the control loop calls `record_step` while API/GUI threads start, stop, save
or discard; one lock serialises them.

Must not import FastAPI or viser.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory

RECORDER_STATES = ("idle", "recording", "stopped")
SOURCE_OF_INPUT = {"webcam": "webcam", "stream": "stream", "teleop": "teleop", "file": "stream"}


class RecorderError(RuntimeError):
    """A recorder command that does not fit its state (save with nothing recorded, ...)."""


@dataclass
class RecordingMeta:
    """Metadata fixed when a recording starts."""

    task: str
    demonstrator: str
    input_source: str  # webcam | stream | teleop
    control_mode: str  # position | velocity
    pso_enabled: bool
    pso_settings: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def store_source(self) -> str:
        """The store's `source` value for this input (see backend.store.demos.SOURCES)."""
        return SOURCE_OF_INPUT.get(self.input_source, "studio")


class Recorder:
    """Accumulates the steps of one episode; `max_steps` bounds memory and episode length."""

    def __init__(self, max_steps: int = 2000, *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
        self.max_steps = max_steps
        self._clock = clock
        self._lock = threading.Lock()
        self._clear()
        self.state = "idle"

    def _clear(self) -> None:
        self.meta: RecordingMeta | None = None
        self.init_state: dict[str, np.ndarray] = {}
        self._obs: list[np.ndarray] = []
        self._act: list[np.ndarray] = []
        self._rew: list[float] = []
        self._goal: list[bool] = []
        self._qpos: list[np.ndarray] = []
        self._qvel: list[np.ndarray] = []
        self._kp: list[np.ndarray | None] = []
        self._pso: list[bool] = []
        self._final_obs: np.ndarray | None = None
        self._first_t: float | None = None  # clock at the first and last recorded step
        self._last_t: float | None = None

    # ------------------------------------------------------------ commands
    def start(self, init_state: dict[str, np.ndarray], meta: RecordingMeta) -> None:
        """Begin a new episode from `init_state` (the simulation's state right now)."""
        with self._lock:
            if self.state == "recording":
                raise RecorderError("already recording; stop, save or discard first")
            self._clear()
            self.meta = meta
            self.init_state = {k: np.array(v, dtype=np.float64, copy=True)
                               for k, v in init_state.items()}
            self.state = "recording"

    def record_step(self, observation: np.ndarray, action: np.ndarray, reward: float,
                    goal: bool, qpos: np.ndarray, qvel: np.ndarray,
                    keypoints: np.ndarray | None, pso_active: bool,
                    next_observation: np.ndarray) -> bool:
        """Append one control step (no-op unless recording). Returns True when the episode
        reached `max_steps` and the recorder stopped itself."""
        with self._lock:
            if self.state != "recording":
                return False
            self._obs.append(np.array(observation, dtype=np.float64, copy=True))
            self._act.append(np.array(action, dtype=np.float64, copy=True))
            self._rew.append(float(reward))
            self._goal.append(bool(goal))
            self._qpos.append(np.array(qpos, dtype=np.float64, copy=True))
            self._qvel.append(np.array(qvel, dtype=np.float64, copy=True))
            self._kp.append(None if keypoints is None
                            else np.array(keypoints, dtype=np.float64, copy=True))
            self._pso.append(bool(pso_active))
            self._final_obs = np.array(next_observation, dtype=np.float64, copy=True)
            self._last_t = self._clock()
            if self._first_t is None:
                self._first_t = self._last_t
            if len(self._obs) >= self.max_steps:
                self.state = "stopped"
                return True
            return False

    def stop(self) -> int:
        """Stop recording (keeps the episode for save/discard); returns its length."""
        with self._lock:
            if self.state == "recording":
                self.state = "stopped"
            return len(self._obs)

    def discard(self) -> int:
        """Drop the episode; returns how many steps were dropped."""
        with self._lock:
            dropped = len(self._obs)
            self._clear()
            self.state = "idle"
            return dropped

    # ------------------------------------------------------------ views
    def real_time_factor(self, control_rate_hz: float | None) -> float | None:
        """Recorded steps per second over the rate asked for (None before two steps)."""
        if (not control_rate_hz or self._first_t is None or self._last_t is None
                or self._last_t <= self._first_t):
            return None
        return (len(self._obs) - 1) / ((self._last_t - self._first_t) * control_rate_hz)

    @property
    def length(self) -> int:
        return len(self._obs)

    @property
    def goal_steps(self) -> int:
        return int(sum(self._goal))

    def trajectory(self) -> Trajectory:
        """The episode so far as a Trajectory (raises RecorderError if empty)."""
        with self._lock:
            return self._trajectory_locked()

    def _trajectory_locked(self) -> Trajectory:
        if self.meta is None or not self._obs:
            raise RecorderError("nothing recorded: start a recording and take some steps")
        keypoints = None
        if any(k is not None for k in self._kp):
            # Steps before the first tracker frame (or teleop steps) have no keypoints: NaN rows.
            keypoints = np.stack([k if k is not None else np.full((21, 3), np.nan)
                                  for k in self._kp])
        return Trajectory(
            task=self.meta.task,
            observations=np.stack(self._obs), actions=np.stack(self._act),
            rewards=np.asarray(self._rew), goal_achieved=np.asarray(self._goal, dtype=bool),
            qpos=np.stack(self._qpos), qvel=np.stack(self._qvel), keypoints=keypoints,
            pso_active=np.asarray(self._pso, dtype=bool), init_state=dict(self.init_state),
            final_observation=self._final_obs)

    def save(self, store: Any, *, tags: list[str] | None = None, notes: str = "") -> int:
        """Store the episode atomically (stopping it first) and return the demo id.

        On a store error the episode is kept, so the user can retry.
        """
        from backend.store import DemoMeta

        with self._lock:
            if self.state == "recording":
                self.state = "stopped"
            traj = self._trajectory_locked()
            meta = self.meta
            assert meta is not None
            extra = dict(meta.extra)
            extra["input_source"] = meta.input_source
            extra["keypoint_steps"] = int(sum(k is not None for k in self._kp))
            factor = self.real_time_factor(extra.get("control_rate_hz"))
            if factor is not None:
                # How fast the take ran against the MDP's clock: below 1 the demonstrator saw
                # the hand in slow motion (the steps themselves are the MDP's either way).
                extra["real_time_factor"] = round(factor, 3)
            demo_meta = DemoMeta(
                task=meta.task, demonstrator=meta.demonstrator, source=meta.store_source,
                control_mode=meta.control_mode, pso_enabled=meta.pso_enabled,
                pso_settings=dict(meta.pso_settings), tags=list(tags or []), notes=notes,
                extra=extra)
            demo_id = store.demos.add(traj, demo_meta)
            self._clear()
            self.state = "idle"
            return demo_id

    def status(self) -> dict[str, Any]:
        rate = None if self.meta is None else self.meta.extra.get("control_rate_hz")
        factor = self.real_time_factor(rate)
        return {"state": self.state, "steps": self.length, "goal_steps": self.goal_steps,
                "max_steps": self.max_steps,
                "pso_steps": int(sum(self._pso)),
                "real_time_factor": None if factor is None else round(factor, 3)}
