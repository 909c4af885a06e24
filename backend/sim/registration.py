"""Gymnasium ids of the tasks: `gymnasium.make("DexStudio/Relocate-v1")` (Door, Hammer, Pen).

Registered when `backend.sim` is imported (its `__init__` calls `register_envs()`), or by
naming the module in the id: `gymnasium.make("backend.sim:DexStudio/Door-v1")`. Gymnasium 1.x
no longer loads `gymnasium.envs` entry points of installed packages, so an entry point in
pyproject.toml would register nothing. The entry point is a string: registering imports
neither MuJoCo nor the environment module. `-v1` because the observations are those of
gymnasium-robotics' `AdroitHand*-v1`; the reward is DAPG's (see backend/sim/tasks.py).
"""

from __future__ import annotations

import gymnasium

from backend.sim.constants import HORIZONS, TASK_NAMES

NAMESPACE = "DexStudio"
VERSION = 1
#: task name → Gymnasium id
ENV_IDS: dict[str, str] = {task: f"{NAMESPACE}/{task.capitalize()}-v{VERSION}"
                           for task in TASK_NAMES}


def register_envs() -> None:
    """Register every task (idempotent: an id already registered is left alone)."""
    for task, env_id in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        # The environment truncates at its own horizon (a task setting); the spec says the
        # default one too, as gymnasium-robotics' does, because tools read it. A longer
        # horizon needs both: gymnasium.make(id, horizon=H, max_episode_steps=H).
        gymnasium.register(id=env_id, entry_point="backend.sim.env:AdroitEnv",
                           kwargs={"task": task}, max_episode_steps=HORIZONS[task])
