"""Which tasks can be demonstrated through the retargeter, and with what (keyed by task name).

A task's retargeting facts live here in one place, not as `if task == …` chains: its PSO
energy and proximity rule (backend.retarget.energies), its synthetic demonstrator and that
demonstrator's settings class (backend.retarget.synthetic, backend.retarget.synthetic_door,
backend.retarget.synthetic_hammer, backend.retarget.synthetic_pen), and the body the hand
grasps. The hand's embodiment needs no entry: the base alignment reads the arm's joints from
the model (relocate six, door four, hammer two with the wrist joining the fit;
backend.retarget.alignment), or finds none and drives the wrist of a fixed mount instead
(pen; backend.retarget.wrist_mount).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco

from backend.retarget.energies import DoorEnergy, GraspEnergy, HammerEnergy, PenEnergy
from backend.retarget.synthetic import (
    DemonstratorConfig,
    SyntheticConfig,
    SyntheticDemonstrator,
)
from backend.retarget.synthetic_door import DoorDemonstrator, DoorSyntheticConfig
from backend.retarget.synthetic_hammer import HammerDemonstrator, HammerSyntheticConfig
from backend.retarget.synthetic_pen import PenDemonstrator, PenSyntheticConfig
from backend.sim.tasks import Task


@dataclass(frozen=True)
class RetargetTask:
    """What demonstrating one task through the retargeter needs."""

    energy: Callable[..., Any]
    """(task, model, pso_config) → the PSO energy object (see backend.retarget.energies)."""
    demonstrator: Callable[..., Any]
    """(task, *, config, seed, workspace) → the synthetic demonstrator."""
    synthetic_config: type[DemonstratorConfig]
    """The demonstrator's settings (a SettingsModel: `--synthetic KEY=VALUE` overrides its
    fields)."""
    grasped_body: str
    """The body the hand grasps (a step "under contact" touches it; benchmarks/retarget.py)."""
    how_to: str
    """How a person demonstrates the task, one sentence (the studio's panel shows it): what
    the synthetic demonstrator does and was measured to need (docs/demonstrating.md)."""


RETARGET_TASKS: dict[str, RetargetTask] = {
    "relocate": RetargetTask(
        GraspEnergy, SyntheticDemonstrator, SyntheticConfig, "Object",
        "Close your hand round the ball, lift it, carry it to the target and keep it there."),
    "door": RetargetTask(
        DoorEnergy, DoorDemonstrator, DoorSyntheticConfig, "latch",
        "Hook your fingers over the lever, turn it down by rolling your forearm, then pull the "
        "door towards you fast and let go half-way: your arm's reach ends before the door is "
        "open far enough, its swing does the rest."),
    "hammer": RetargetTask(
        HammerEnergy, HammerDemonstrator, HammerSyntheticConfig, "Object",
        "Grip the handle firmly, lift the hammer and strike the nail's head twice, quickly: "
        "the nail must be in well before the episode ends."),
    "pen": RetargetTask(
        PenEnergy, PenDemonstrator, PenSyntheticConfig, "Object",
        "Start at once: roll the pen with your wrist and fingers to the shown orientation in "
        "about a third of a second, then hold it there without dropping it."),
}


def retarget_task(name: str) -> RetargetTask:
    """The entry of a task (KeyError naming the tasks that have one)."""
    try:
        return RETARGET_TASKS[name]
    except KeyError:
        raise KeyError(f"task {name!r} cannot be demonstrated through the retargeter yet; "
                       f"supported: {', '.join(RETARGET_TASKS)}") from None


def make_energy(task: Task, model: mujoco.MjModel, config: Any) -> Any:
    """The PSO energy object of `task` (see backend.retarget.energies)."""
    return retarget_task(task.name).energy(task, model, config)


def make_demonstrator(task: Task, **kwargs: Any) -> Any:
    """The synthetic demonstrator of `task` (keyword arguments as its class takes them)."""
    return retarget_task(task.name).demonstrator(task, **kwargs)
