"""What a studio session runs (`SessionSettings`) and the errors its commands raise.

The settings are validated once, here (the REST schemas in backend.api check types and
ranges of their own fields; the PSO overrides are checked against `PSO_LIMITS`). Must not
import FastAPI.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from backend.retarget.pso import PSOConfig
from backend.retarget.retargeter import RetargetConfig
from backend.sim import tasks as task_registry

INPUT_SOURCES = ("webcam", "stream", "teleop")
MODES = ("live", "playback", "watch")

#: What a session calls with each message it emits (state replies, errors).
Listener = Callable[[dict[str, Any]], None]


class SessionError(RuntimeError):
    """A session command that cannot be carried out now (wrong state); the message says what
    to change."""


class SettingsError(SessionError, ValueError):
    """A session setting with a bad value; the message names it."""


# Bounds of the PSO settings a session accepts (a swarm of a million particles would take
# the server down, not help a demonstrator).
PSO_LIMITS: dict[str, tuple[float, float]] = {
    "n_particles": (2, 256), "iterations": (1, 100), "ftol_iter": (1, 100), "threads": (1, 8),
    "activation_distance": (0.005, 0.5), "w": (0.0, 2.0), "c1": (0.0, 5.0), "c2": (0.0, 5.0),
}


@dataclass(frozen=True)
class SessionSettings:
    """What a session runs; changing task, control mode or PSO rebuilds sim and retargeter."""

    task: str = "relocate"
    """Task name (relocate, door, hammer, pen)."""
    demonstrator: str = "anonymous"
    """Who demonstrates (stored with every demo; selects the hand calibration)."""
    input_source: str = "webcam"
    """webcam | stream | teleop."""
    control_mode: str = "position"
    """position | velocity (see backend.retarget.control)."""
    pso_enabled: bool = False
    """Refine grasps with PSO while the palm is near the object."""
    pso: dict[str, Any] = field(default_factory=dict)
    """Overrides of PSOConfig fields (n_particles, iterations, c1, c2, ...)."""
    seed: int = 0
    """Seed of the initial-state draw (reset with a new seed for a new layout)."""
    control_rate_hz: float = 100.0
    """Control-loop rate; 100 Hz is the simulation's real time."""
    max_record_steps: int = 0
    """A recording stops itself after this many steps (0: the task's horizon)."""
    scene_rate_hz: float = 60.0
    """Most pose updates pushed to each viewer per second."""

    def validate(self) -> None:
        if self.task not in task_registry.task_names():
            raise SettingsError(f"unknown task {self.task!r}; expected one of "
                               f"{', '.join(task_registry.task_names())}")
        if self.input_source not in INPUT_SOURCES:
            raise SettingsError(f"unknown input_source {self.input_source!r}; expected one of "
                               f"{', '.join(INPUT_SOURCES)}")
        if self.control_mode not in ("position", "velocity"):
            raise SettingsError(f"unknown control_mode {self.control_mode!r}; expected position "
                               "or velocity")
        if not self.demonstrator or len(self.demonstrator) > 128:
            raise SettingsError("demonstrator must be 1-128 characters")
        if not 1.0 <= self.control_rate_hz <= 1000.0:
            raise SettingsError(f"control_rate_hz must be in [1, 1000], got {self.control_rate_hz}")
        if not 1.0 <= self.scene_rate_hz <= 240.0:
            raise SettingsError(f"scene_rate_hz must be in [1, 240], got {self.scene_rate_hz}")
        if not 0 <= self.max_record_steps <= 20_000:
            raise SettingsError(f"max_record_steps must be in [0, 20000], got {self.max_record_steps}")
        self.pso_config()

    def pso_config(self) -> PSOConfig:
        allowed = {f for f in PSOConfig.__dataclass_fields__}
        unknown = set(self.pso) - allowed
        if unknown:
            raise SettingsError(f"unknown PSO setting(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        for key, value in self.pso.items():
            if value is None and key == "seed":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise SettingsError(f"PSO setting {key!r} must be a finite number, got {value!r}")
            low, high = PSO_LIMITS.get(key, (-1e6, 1e6))
            if not low <= value <= high:
                raise SettingsError(f"PSO setting {key!r} must be in [{low:g}, {high:g}], got {value!r}")
        try:
            return PSOConfig(**self.pso)
        except (TypeError, ValueError) as exc:
            raise SettingsError(f"bad PSO settings: {exc}") from exc

    def retarget_config(self) -> RetargetConfig:
        return RetargetConfig(control=self.control_mode, pso_enabled=self.pso_enabled,
                              pso=self.pso_config())
