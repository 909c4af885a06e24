"""A simulation of one task (model + data) and the Gymnasium-compatible environment over it.

`Simulation` is the low-level unit that the samplers, the retargeter/PSO and the studio step;
`AdroitEnv` wraps one for code that expects the Gymnasium API; `backend.sim` registers it as
`DexStudio/Relocate-v1` etc. (backend/sim/registration.py). Must not import torch, FastAPI
or the store.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np

from backend.sim import constants as C
from backend.sim.tasks import Task, load


class Simulation:
    """One MuJoCo model/data pair running a task's MDP (private model copy: see tasks.py)."""

    def __init__(self, task: Task, *, sensors: bool | None = None) -> None:
        # sensors=None: MuJoCo's sensor stage runs only if the task observes sensors (hammer);
        # the touch sensors never change the dynamics and cost ~20% of a free-hand step.
        self.task = task
        self.model = task.new_model(sensors=sensors)
        self.data = mujoco.MjData(self.model)
        self.frame_skip = task.config.frame_skip
        mujoco.mj_forward(self.model, self.data)

    def reset(self, state: dict[str, Any]) -> np.ndarray:
        """Set an init_state_dict (DAPG format); returns the observation."""
        self.task.set_state(self.model, self.data, state)
        return self.task.observe(self.model, self.data)

    def apply(self, action: np.ndarray) -> None:
        """Send a [-1, 1] action to the actuators and advance one control step."""
        self.data.ctrl[:] = self.task.scale_action(action)
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)

    def apply_ctrl(self, ctrl: np.ndarray) -> None:
        """Advance one control step with raw actuator targets (already in actuator units)."""
        self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """apply() then (observation, reward, goal_achieved)."""
        self.apply(action)
        reward, goal = self.task.reward(self.model, self.data)
        return self.task.observe(self.model, self.data), reward, goal

    def observe(self) -> np.ndarray:
        return self.task.observe(self.model, self.data)

    def get_state(self) -> dict[str, np.ndarray]:
        return self.task.get_state(self.model, self.data)

    def copy_from(self, other: Simulation) -> None:
        """Make this simulation an exact copy of another of the same task (layout and state)."""
        self.copy_layout_from(other)
        mujoco.mj_copyData(self.data, other.model, other.data)

    def copy_layout_from(self, other: Simulation) -> None:
        """Take another simulation's scene layout (object, target and tool placement), which
        the tasks keep in the model."""
        self.model.body_pos[:] = other.model.body_pos
        self.model.body_quat[:] = other.model.body_quat
        self.model.site_pos[:] = other.model.site_pos


class AdroitEnv(gymnasium.Env):
    """Gymnasium environment of an Adroit task (observations as gymnasium-robotics v1,
    rewards as DAPG's mj_envs). `info` holds the per-step `goal_achieved` and, at the end of
    an episode, `episode_success` by the task's success rule. The episode is truncated at
    the task's horizon by the environment itself (the horizon is a task setting).

    Keyword arguments: the task's settings (`horizon`, `frame_skip`, `success_steps`,
    `reward_type`; see `TaskConfig`) and, for `render_mode="rgb_array"`, `width`, `height`
    and `camera_name` (`studio`, the studio's default view, or an MJCF camera of the task).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        # One frame per control step: timestep 0.002 s × frame_skip 5.
        "render_fps": round(1 / (C.TIMESTEP * C.FRAME_SKIP)),
    }

    def __init__(self, task: Task | str = "relocate", *, render_mode: str | None = None,
                 width: int = 320, height: int = 240, camera_name: str = "studio",
                 **task_overrides: Any) -> None:
        if isinstance(task, str):
            try:
                task = load(task, **task_overrides)
            except KeyError as exc:  # an unknown setting: name it like a bad keyword argument
                raise TypeError(f"{exc.args[0]}; rendering: render_mode, width, height, "
                                "camera_name") from None
        elif task_overrides:
            raise TypeError(f"task settings {sorted(task_overrides)} given with a Task object; "
                            "set them in its config instead")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = task
        self.sim = Simulation(self.task)
        self.render_mode = render_mode
        self._render_args = {"width": width, "height": height, "camera": camera_name}
        self._renderer: Any = None
        if render_mode is not None:
            from backend.sim.render import RenderOptions, camera_names

            RenderOptions(camera=camera_name, width=width, height=height)  # bad values fail now
            if camera_name not in camera_names(self.sim.model):
                raise ValueError(f"unknown camera_name {camera_name!r}; task {task.name} has "
                                 f"{', '.join(camera_names(self.sim.model))}")
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (self.task.act_dim,), np.float32)
        self._t = 0
        self._goal_steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "initial_state_dict" in options:
            state = options["initial_state_dict"]
        else:
            state = self.task.sample_initial_state(self.np_random)
        obs = self.sim.reset(state)
        self._t = 0
        self._goal_steps = 0
        return obs, {"goal_achieved": False}

    def step(self, action):
        obs, reward, goal = self.sim.step(np.asarray(action, dtype=np.float64))
        self._t += 1
        self._goal_steps += int(goal)
        truncated = self._t >= self.task.config.horizon
        info: dict[str, Any] = {"goal_achieved": goal, "success": goal}
        if truncated:
            info["episode_success"] = self.task.config.succeeded(self._goal_steps)
        return obs, reward, False, truncated, info

    def render(self) -> np.ndarray | None:
        """The current state as an (height, width, 3) uint8 RGB frame (`rgb_array`), or None
        without a render mode. The offscreen renderer is made at the first call."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from backend.sim.render import FrameRenderer

            self._renderer = FrameRenderer(self.sim.model, **self._render_args)
        return self._renderer.render(self.sim.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def get_state(self) -> dict[str, np.ndarray]:
        """Current state as a DAPG init_state_dict."""
        return self.sim.get_state()

    def set_state(self, init_state_dict: dict[str, Any]) -> np.ndarray:
        """Set a DAPG init_state_dict (any task's format); returns the observation."""
        return self.sim.reset(init_state_dict)
