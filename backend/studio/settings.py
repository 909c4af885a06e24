"""What a studio session runs (`SessionSettings`) and the errors its commands raise.

The settings are validated once, when they are made (a settings model: see
`backend.core.settings_model`); the PSO overrides are checked against `PSOConfig`, whose
bounds are also what a session may ask for. The REST schemas in backend.api check types and
ranges of their own fields. Must not import FastAPI.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from backend.core.settings_model import ConfigError, SettingsModel
from backend.retarget.control import CONTROL_MODES
from backend.retarget.pso import PSOConfig
from backend.retarget.retargeter import RetargetConfig
from backend.sim.constants import TASK_NAMES

INPUT_SOURCES = ("webcam", "stream", "teleop")
MODES = ("live", "playback", "watch")

#: What a session calls with each message it emits (state replies, errors).
Listener = Callable[[dict[str, Any]], None]


class SessionError(RuntimeError):
    """A session command that cannot be carried out now (wrong state); the message says what
    to change."""


class SettingsError(SessionError, ConfigError):
    """A session setting with a bad value; the message names it (and `field` alone)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        ConfigError.__init__(self, message, field)


class SessionSettings(SettingsModel):
    """What a session runs; changing task, control mode or PSO rebuilds sim and retargeter."""

    error_class: ClassVar[type[ConfigError]] = SettingsError

    task: Literal[TASK_NAMES] = "relocate"
    """Task name (relocate, door, hammer, pen)."""
    demonstrator: str = Field("anonymous", min_length=1, max_length=128)
    """Who demonstrates (stored with every demo; selects the hand calibration)."""
    input_source: Literal[INPUT_SOURCES] = "webcam"
    """webcam | stream | teleop."""
    control_mode: Literal[CONTROL_MODES] = "position"
    """position | velocity (see backend.retarget.control)."""
    pso_enabled: bool = False
    """Refine grasps with PSO while the palm is near the object."""
    pso: dict[str, Any] = Field(default_factory=dict)
    """Overrides of PSOConfig fields (n_particles, iterations, c1, c2, ...)."""
    seed: int = Field(0, ge=0, le=2**63 - 1)
    """Seed of the initial-state draw (reset with a new seed for a new layout)."""
    control_rate_hz: float = Field(100.0, ge=1.0, le=1000.0)
    """Control-loop rate; 100 Hz is the simulation's real time."""
    max_record_steps: int = Field(0, ge=0, le=20_000)
    """A recording stops itself after this many steps (0: the task's horizon)."""
    scene_rate_hz: float = Field(60.0, ge=1.0, le=240.0)
    """Most pose updates pushed to each viewer per second."""

    @model_validator(mode="after")
    def _pso_overrides_are_settings(self) -> SessionSettings:
        self.pso_config()
        return self

    def pso_config(self) -> PSOConfig:
        """The PSO settings: PSOConfig's defaults with this session's overrides."""
        try:
            return PSOConfig.from_dict(self.pso)
        except ConfigError as exc:
            raise SettingsError(exc.message, f"pso.{exc.field}" if exc.field else "pso") from exc

    def retarget_config(self) -> RetargetConfig:
        return RetargetConfig(control=self.control_mode, pso_enabled=self.pso_enabled,
                              pso=self.pso_config())
