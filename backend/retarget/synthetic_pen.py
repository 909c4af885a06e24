"""A synthetic human demonstrator for pen: keypoint streams for tests and benchmarks.

The same person as relocate's (backend.retarget.synthetic: a hand of its own size and
proportions, tracking noise, self-occlusion errors, latency, phase-timing jitter, closing
without haptic feedback by a noisy margin), doing what the DAPG pen demonstrations do: it
looks at the goal pen on the screen (misjudging its orientation by `orientation_error_rad`),
and after a reaction time rolls the pen toward it in the fixed hand, with the wrist and in
finger gaits — curling the little and ring fingers under the pen to tip it, the index and
middle fingers and the thumb pushing its far end round — then holds it there. Its frames go
through exactly the tracker path of relocate's (`TrackedDemonstrator.episode`): validation,
calibration, alignment (here: the tracked hand's orientation → the wrist, see
backend.retarget.wrist_mount), IK, control, PSO.

No DAPG human pen demos ship with the project (data/dapg holds door's), so the gait is
measured from the released DAPG pen policy, which was trained from them: the 24 hand joints
over time, linear in the goal's Euler angles (backend.retarget.pen_gait,
benchmarks/pen_gait.py). Replayed open loop with no tracker and no noise, that gait turns
the pen to its goal in about half of the episodes; the rest of its imperfections are the
demonstrator's, and whether the pen follows is left to physics — nothing here watches the
pen (a person's visual corrections are what PSO's energy stands in for).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from backend.retarget.alignment import WorkspaceMapping
from backend.retarget.pen_gait import GAIT, goal_euler, joints_at
from backend.retarget.synthetic import SQUEEZE, DemonstratorConfig, TrackedDemonstrator
from backend.sim.tasks import Task

# The hand's finger joints at the start (the pen lying on the flat hand) and once the gait has
# turned the pen, for a goal at Euler angles (0, 0): the gait's first and last knots.
PEN_START_POSTURE = GAIT[0, 2:, 0].copy()
PEN_HOLD_POSTURE = GAIT[-1, 2:, 0].copy()


class PenSyntheticConfig(DemonstratorConfig):
    """pen's synthetic demonstrator: relocate's imperfections, pen's gait."""

    reaction_s: float = Field(0.05, ge=0.0, le=10.0)
    """Mean time from the episode's start to the first motion, seconds (the goal is shown
    from the start; on top of the tracker's latency)."""
    orientation_error_rad: float = Field(0.1, ge=0.0, le=math.pi)
    """Std of the misjudged goal orientation, per Euler angle (x, y), radians (a pen's
    tilt on a screen is judged less well than its position)."""
    gait_jitter: float = Field(0.1, ge=0.0, le=1.0)
    """Relative std of the gait's speed per episode (how fast this try is rolled; kept in
    0.6–1.4 × the measured speed)."""


@dataclass(frozen=True)
class PenPlan:
    """What the demonstrator means to do in one pen episode (seconds, radians)."""

    euler: np.ndarray  # (2,) the goal orientation it believes it sees (Euler x, y)
    start: float  # when it starts to move
    pace: float  # gait seconds per second (1: the measured speed)
    margins_mm: np.ndarray  # (5,) closure past the gait's posture per finger
    offset: np.ndarray  # (22,) finger joint offset those margins stand for

    def gait_time(self, t: float) -> float:
        """Time into the measured gait at episode time t (0 before the start)."""
        return max(0.0, (t - self.start) * self.pace)


class PenDemonstrator(TrackedDemonstrator):
    """A person with a hand of their own who turns the pen in front of a tracker."""

    task_name = "pen"
    config_class = PenSyntheticConfig
    touch_posture = PEN_HOLD_POSTURE
    squeeze = SQUEEZE

    def __init__(self, task: Task, *, config: PenSyntheticConfig | None = None, seed: int = 0,
                 workspace: WorkspaceMapping | None = None) -> None:
        super().__init__(task, config=config, seed=seed, workspace=workspace)
        self._q_open = np.clip(PEN_START_POSTURE, self.hand.lower, self.hand.upper)
        self._travel = float(np.mean(np.abs(PEN_HOLD_POSTURE - PEN_START_POSTURE)))

    def plan(self, init_state: dict[str, np.ndarray], rng: np.random.Generator) -> PenPlan:
        """The episode as this demonstrator intends it (with its misjudgements and jitter)."""
        cfg = self.config
        euler = (goal_euler(np.asarray(init_state["desired_orien"], dtype=float))
                 + rng.normal(0.0, cfg.orientation_error_rad, 2))
        start = max(0.0, cfg.reaction_s + float(rng.normal(0.0, cfg.closure_timing_jitter_s)))
        pace = float(np.clip(rng.normal(1.0, cfg.gait_jitter), 0.6, 1.4))
        margins = (rng.normal(cfg.closure_margin_mean_mm, cfg.closure_margin_std_mm)
                   + rng.normal(0.0, cfg.finger_margin_std_mm, 5))
        return PenPlan(euler=euler, start=start, pace=pace, margins_mm=margins,
                       offset=(margins * 1e-3) @ self._squeeze_per_m)

    def intent(self, plan: PenPlan, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(wrist joints (WRJ1, WRJ0), finger joints (22,)) meant at time t."""
        joints = joints_at(GAIT, plan.euler, plan.gait_time(t))
        fingers = joints[2:]
        # The closure error grows in as the fingers curl from the flat hand (none on the
        # flat hand: nothing to misjudge there yet).
        curled = min(1.0, float(np.mean(np.abs(fingers - PEN_START_POSTURE))) / self._travel)
        fingers = np.clip(fingers + curled * plan.offset, self.hand.lower, self.hand.upper)
        wrist = np.clip(joints[:2], self.base.lower, self.base.upper)
        return wrist, fingers
