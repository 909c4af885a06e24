"""Does a take train? The checks a demonstrator hears right after recording, and the
`quality` report the store keeps per demo (docs/demonstrating.md, "What the task asks of a
demonstration"): success by the task's rule, when the hand reached the object, how long the
goal held, whether it was lost before the end, tracker dropouts, and action jitter. Each
check has a plain-words hint; the verdict is `good` (keep it for training), `trim` (it
succeeded but the end shows the goal lost: cut the tail) or `re-record`.

Pure functions of the stored arrays and the task's class facts (no simulation). Must not
import the store, FastAPI or the learning code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.constants import FRAME_SKIP, TIMESTEP
from backend.sim.tasks import default_config, task_class

VERSION = 2  # of the report's checks (recomputed by `dexstudio demos quality --recompute`)
REACH_M = 0.08  # hand within this of the object: reached
LATE_REACH_S = 1.0  # the recordings that trained DAPG reached within about a second
DROPOUT_STEPS = 10  # held-over tracker frames in a row that count as a dropout
TRIM_STEPS = 5  # a goal lost for fewer steps at the very end is noise, not a lost grip
JITTER_FACTOR = 2.0  # action jitter above this many times the task's typical is shaky
TYPICAL_MIN_DEMOS = 5  # a typical jitter needs at least this many stored demos behind it
VERDICTS = ("good", "trim", "re-record")


def _distance(task: Any, observations: np.ndarray) -> np.ndarray | None:
    fields = getattr(task, "reach_fields", None)
    if not fields:
        return None
    vector = observations[:, task.obs_fields[fields[0]]]
    if len(fields) == 2:
        vector = vector - observations[:, task.obs_fields[fields[1]]]
    return np.linalg.norm(vector, axis=1)


def _longest_run(flags: np.ndarray) -> int:
    best = run = 0
    for flag in flags:
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def take_quality(traj: Trajectory, *, control_hz: float | None = None,
                 typical_jitter: tuple[float, int] | None = None) -> dict[str, Any]:
    """The quality report of one take (JSON-ready). `control_hz`: the MDP's (100).
    `typical_jitter`: (the median action jitter, how many demos) of the stored demos of the
    same task, control mode and source (`DemoRepository.typical_jitter`); with fewer than
    TYPICAL_MIN_DEMOS behind it the jitter is reported without a verdict."""
    task = task_class(traj.task)
    config = default_config(traj.task)
    hz = control_hz or 1.0 / (TIMESTEP * FRAME_SKIP)
    goal = (np.zeros(traj.length, dtype=bool) if traj.goal_achieved is None
            else np.asarray(traj.goal_achieved, dtype=bool))
    goal_steps = int(goal.sum())
    success = bool(config.succeeded(goal_steps))
    first_goal = int(np.argmax(goal)) if goal.any() else None
    last_goal = int(len(goal) - 1 - np.argmax(goal[::-1])) if goal.any() else None
    lost_at_end = 0 if last_goal is None else traj.length - 1 - last_goal
    distance = _distance(task, traj.observations)
    reached = None if distance is None else (
        int(np.argmax(distance < REACH_M)) if (distance < REACH_M).any() else -1)
    actions = np.asarray(traj.actions, dtype=np.float64)
    jitter = float(np.abs(np.diff(actions, n=2, axis=0)).mean()) if len(actions) > 2 else 0.0
    dropout = None
    if traj.keypoints is not None and len(traj.keypoints) > 1:
        frames = np.asarray(traj.keypoints).reshape(len(traj.keypoints), -1)
        held = np.all(np.isclose(frames[1:], frames[:-1]), axis=1)
        dropout = _longest_run(held)

    checks: list[dict[str, Any]] = []

    def check(name: str, ok: bool | None, text: str, hint: str) -> None:
        checks.append({"check": name, "ok": ok, "text": text, "hint": "" if ok else hint})

    check("success", success,
          f"goal held on {goal_steps} steps (success needs more than {config.success_steps})",
          "the goal was never reached" if first_goal is None else
          f"the goal was reached at {first_goal / hz:.2f} s but held only {goal_steps} steps: "
          "grip firmly before lifting and hold at the goal")
    if reached is not None:
        late = reached < 0 or reached / hz > LATE_REACH_S
        check("reach", not late,
              "never reached the object" if reached < 0 else
              f"reached the object after {reached / hz:.2f} s",
              f"reach within about {LATE_REACH_S:.0f} s: a late reach leaves few steps at the goal")
    if first_goal is not None:
        check("hold", lost_at_end <= TRIM_STEPS,
              "held at the goal until the end" if lost_at_end <= TRIM_STEPS else
              f"goal lost {lost_at_end / hz:.2f} s before the end",
              "hold until the recording stops (do not let go): trim the tail, or re-record")
    if dropout is not None:
        check("tracking", dropout < DROPOUT_STEPS,
              f"longest tracker dropout {dropout} steps",
              "keep the hand in view: a dropout shows a hand that stands still")
    if typical_jitter is not None and typical_jitter[1] >= TYPICAL_MIN_DEMOS and typical_jitter[0] > 0:
        typical, n = typical_jitter
        ratio = jitter / typical
        check("jitter", ratio <= JITTER_FACTOR,
              f"action jitter {jitter:.3f}, {ratio:.1f}× this task's typical {typical:.3f} "
              f"(median of {n} stored demos like it)",
              f"a shaky take (over {JITTER_FACTOR:.0f}× the typical): move more smoothly, keep "
              "the hand well lit and in view; the learner imitates the shake too")
    else:
        check("jitter", None, f"action jitter {jitter:.3f} (mean |second difference|; no "
                              f"typical yet: fewer than {TYPICAL_MIN_DEMOS} demos like it)", "")

    if not success:
        verdict, summary = "re-record", f"re-record: {checks[0]['hint']}"
    elif lost_at_end > TRIM_STEPS:
        verdict = "trim"
        summary = (f"trim: the goal was lost in the last {lost_at_end} steps; cut them (the "
                   "learner imitates the end too) or re-record")
    else:
        verdict, summary = "good", "good for training"
    return {"version": VERSION, "verdict": verdict, "summary": summary, "success": success,
            "goal_steps": goal_steps, "first_goal_step": first_goal,
            "steps_lost_at_end": lost_at_end, "reach_step": reached, "dropout_steps": dropout,
            "action_jitter": jitter,
            "typical_jitter": None if typical_jitter is None else typical_jitter[0],
            "steps": traj.length, "checks": checks}
