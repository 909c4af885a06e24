"""The four Adroit tasks (relocate, door, hammer, pen) as MDP definitions over raw MuJoCo, and
their registry: `default_config(name)`, `load(name, **overrides)`, `task_class(name)`.

What a task is made of (settings, the `Task` base, the velocity-control variant, MDP rows)
is in backend.sim.task_base; its names are re-exported here, where callers import them.
Observations and action scaling are identical to gymnasium-robotics v1; the reward is
mj_envs' (gymnasium-robotics 1.4.2 flips the sign of the palm-distance term in relocate, door
and hammer: not inherited here).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from backend.sim.constants import HORIZONS
from backend.sim.task_base import Augmentation, StateError, Task, TaskConfig
from backend.sim.velocity_servos import VELOCITY_SERVOS, VelocityServos

__all__ = ["VELOCITY_SERVOS", "Augmentation", "Door", "Hammer", "Pen", "Relocate", "StateError",
           "Task", "TaskConfig", "VelocityServos", "default_config", "load", "task_class",
           "task_names"]


def _euler2quat(euler: np.ndarray) -> np.ndarray:
    """gymnasium-robotics' euler → quaternion convention (used by pen's target orientation)."""
    ai, aj, ak = euler[2] / 2, -euler[1] / 2, euler[0] / 2
    si, sj, sk = np.sin(ai), np.sin(aj), np.sin(ak)
    ci, cj, ck = np.cos(ai), np.cos(aj), np.cos(ak)
    cc, cs, sc, ss = ci * ck, ci * sk, si * ck, si * sk
    return np.array([cj * cc + sj * ss, cj * cs - sj * sc, -(cj * ss + sj * cc), cj * sc - sj * cs])


def _mat2euler_rows(mats: np.ndarray) -> np.ndarray:
    """gymnasium-robotics' rotation matrix → euler convention (hammer's observation), for
    (B, 9) row-major matrices → (B, 3)."""
    m = mats.reshape(-1, 3, 3)
    cy = np.sqrt(m[:, 2, 2] * m[:, 2, 2] + m[:, 1, 2] * m[:, 1, 2])
    regular = cy > 4 * np.finfo(np.float64).eps
    return np.stack([np.where(regular, -np.arctan2(m[:, 1, 2], m[:, 2, 2]), 0.0),
                     -np.arctan2(-m[:, 0, 2], cy),
                     np.where(regular, -np.arctan2(m[:, 0, 1], m[:, 0, 0]),
                              -np.arctan2(-m[:, 1, 0], m[:, 1, 1]))], axis=1)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (B, 3) arrays, summed in a fixed order."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _norm3(v: np.ndarray) -> np.ndarray:
    """Row-wise Euclidean norms of a (B, 3) array."""
    return np.sqrt(_dot3(v, v))


def _where(condition: np.ndarray, value: float) -> np.ndarray:
    """`value` where the condition holds, else 0 (a reward bonus per row)."""
    return np.where(condition, value, 0.0)


# ====================================================================== tasks
class Relocate(Task):
    """Grasp the ball and move it to the green target (the thesis's main task)."""

    name = "relocate"
    gymnasium_id = "AdroitHandRelocate-v1"
    obs_dim = 39
    act_dim = 30
    state_shapes: ClassVar = {"qpos": (36,), "qvel": (36,), "obj_pos": (3,), "target_pos": (3,)}
    derived_state_keys = ("hand_qpos", "palm_pos")
    reward_mask_start = 30
    obs_fields: ClassVar = {"hand_qpos": slice(0, 30), "palm_to_object": slice(30, 33),
                            "palm_to_target": slice(33, 36), "object_to_target": slice(36, 39)}
    reach_fields: ClassVar = ("palm_to_object",)
    demo_plot_fields: ClassVar = {"object_target_distance": ("object_to_target", "norm"),
                                  "palm_object_distance": ("palm_to_object", "norm")}
    # Base: ARTx world axis ≈ −x, ARTz ≈ +y (horizontal); ARRy rotates about world +z.
    augmentation = Augmentation(obs_vectors=(30, 33, 36),
                                base_slides=((0, 0, "ARTx"), (2, 2, "ARTz")),
                                base_yaw=(4, 4))

    def _cache_ids(self, model: mujoco.MjModel) -> None:
        super()._cache_ids(model)
        self.obj_body = self._body(model, "Object")
        self.target_site = self._site(model, "target")

    def _sample_layout(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        obj = self._base_model.body_pos[self.obj_body].copy()
        target = self._base_model.site_pos[self.target_site].copy()
        obj[0] = rng.uniform(low=-0.15, high=0.15)
        obj[1] = rng.uniform(low=-0.15, high=0.3)
        target[0] = rng.uniform(low=-0.2, high=0.2)
        target[1] = rng.uniform(low=-0.2, high=0.2)
        target[2] = rng.uniform(low=0.15, high=0.35)
        return {"obj_pos": obj, "target_pos": target}

    def _apply_layout(self, model, state):
        model.body_pos[self.obj_body] = state["obj_pos"]
        model.site_pos[self.target_site] = state["target_pos"]

    def get_state(self, model, data):
        # The layout (body/site offsets), not the object's current world position: set_state
        # writes obj_pos into body_pos and the object joints in qpos add to it. (mj_envs
        # returns xpos here, which only round-trips while the object joints are zero.)
        return {"qpos": data.qpos.copy(), "qvel": data.qvel.copy(),
                "obj_pos": model.body_pos[self.obj_body].copy(),
                "target_pos": model.site_pos[self.target_site].copy()}

    def _mdp_fields(self, model, data):
        return {"qpos": data.qpos, "obj": data.xpos[self.obj_body],
                "palm": data.site_xpos[self.grasp_site], "target": data.site_xpos[self.target_site]}

    def _observe_rows(self, rows):
        c = self._columns(rows)
        obj, palm, target = c["obj"], c["palm"], c["target"]
        return np.concatenate([c["qpos"][:, :-6], palm - obj, palm - target, obj - target], axis=1)

    def dense_reward_rows(self, rows):
        c = self._columns(rows)
        obj, palm, target = c["obj"], c["palm"], c["target"]
        goal_distance = _norm3(obj - target)
        reward = -0.1 * _norm3(palm - obj)  # take hand to object
        lifted = obj[:, 2] > 0.04  # object lifted off the table
        reward = reward + _where(lifted, 1.0)
        reward = reward + np.where(lifted, -0.5 * _norm3(palm - target), 0.0)
        reward = reward + np.where(lifted, -0.5 * goal_distance, 0.0)
        reward = reward + _where(goal_distance < 0.1, 10.0)
        reward = reward + _where(goal_distance < 0.05, 20.0)
        return reward, goal_distance < 0.1

    def target_position(self, model, data) -> np.ndarray:
        return data.site_xpos[self.target_site].copy()

    def goals_from_observations(self, observations):
        return np.linalg.norm(observations[:, self.obs_fields["object_to_target"]], axis=1) < 0.1


class Door(Task):
    """Undo the latch and swing the door open."""

    name = "door"
    gymnasium_id = "AdroitHandDoor-v1"
    obs_dim = 39
    act_dim = 28
    state_shapes: ClassVar = {"qpos": (30,), "qvel": (30,), "door_body_pos": (3,)}
    # The hand's joint features are obs[:27]; the rest (latch, hinge, palm, handle) is the task.
    reward_mask_start = 27
    augmentation = Augmentation(obs_vectors=(29, 32, 35))
    obs_fields: ClassVar = {"hand_qpos": slice(0, 27), "latch": slice(27, 28),
                            "door_hinge": slice(28, 29), "palm_pos": slice(29, 32),
                            "handle_pos": slice(32, 35), "palm_to_handle": slice(35, 38),
                            "door_open": slice(38, 39)}
    reach_fields: ClassVar = ("palm_to_handle",)
    demo_plot_fields: ClassVar = {"door_hinge": ("door_hinge", "value"),
                                  "palm_handle_distance": ("palm_to_handle", "norm")}

    def _cache_ids(self, model):
        super()._cache_ids(model)
        self.hinge_qpos = model.jnt_qposadr[
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "door_hinge")]
        self.handle_site = self._site(model, "S_handle")
        self.door_body = self._body(model, "frame")

    def _sample_layout(self, rng):
        pos = self._base_model.body_pos[self.door_body].copy()
        pos[0] = rng.uniform(low=-0.3, high=-0.2)
        pos[1] = rng.uniform(low=0.25, high=0.35)
        pos[2] = rng.uniform(low=0.252, high=0.35)
        return {"door_body_pos": pos}

    def _apply_layout(self, model, state):
        model.body_pos[self.door_body] = state["door_body_pos"]

    def get_state(self, model, data):
        return {"qpos": data.qpos.copy(), "qvel": data.qvel.copy(),
                "door_body_pos": model.body_pos[self.door_body].copy()}

    def _mdp_fields(self, model, data):
        return {"qpos": data.qpos, "qvel": data.qvel, "handle": data.site_xpos[self.handle_site],
                "palm": data.site_xpos[self.grasp_site]}

    def _observe_rows(self, rows):
        c = self._columns(rows)
        qpos, handle, palm = c["qpos"], c["handle"], c["palm"]
        door = qpos[:, self.hinge_qpos:self.hinge_qpos + 1]
        door_open = np.where(door > 1.0, 1.0, -1.0)
        return np.concatenate([qpos[:, 1:-2], qpos[:, -1:], door, palm, handle, palm - handle,
                               door_open], axis=1)

    def dense_reward_rows(self, rows):
        c = self._columns(rows)
        door = c["qpos"][:, self.hinge_qpos]
        reward = -0.1 * _norm3(c["palm"] - c["handle"])
        reward = reward + -0.1 * (door - 1.57) * (door - 1.57)
        reward = reward + -1e-5 * np.square(c["qvel"]).sum(axis=1)
        reward = reward + _where(door > 0.2, 2.0)
        reward = reward + _where(door > 1.0, 8.0)
        reward = reward + _where(door > 1.35, 10.0)
        return reward, door >= 1.35

    def object_position(self, model, data):
        return data.site_xpos[self.handle_site].copy()

    def goals_from_observations(self, observations):
        return observations[:, self.obs_fields["door_hinge"]][:, 0] >= 1.35


class Hammer(Task):
    """Pick up the hammer and drive the nail into the board."""

    name = "hammer"
    gymnasium_id = "AdroitHandHammer-v1"
    obs_dim = 46
    act_dim = 26
    state_shapes: ClassVar = {"qpos": (33,), "qvel": (33,), "board_pos": (3,)}
    derived_state_keys = ("target_pos",)
    reward_mask_start = 30
    augmentation = None  # the board is fixed in x/y: a z-rotation is not a valid symmetry
    obs_fields: ClassVar = {"hand_qpos": slice(0, 27), "hammer_qvel": slice(27, 33),
                            "palm_pos": slice(33, 36), "hammer_pos": slice(36, 39),
                            "hammer_euler": slice(39, 42), "nail_pos": slice(42, 45),
                            "nail_impact": slice(45, 46)}
    observes_sensors = True  # the nail impact sensor
    reach_fields: ClassVar = ("palm_pos", "hammer_pos")

    def _cache_ids(self, model):
        super()._cache_ids(model)
        self.target_site = self._site(model, "S_target")
        self.obj_body = self._body(model, "Object")
        self.tool_site = self._site(model, "tool")
        self.goal_site = self._site(model, "nail_goal")
        self.board_body = self._body(model, "nail_board")
        self.nail_sensor_adr = model.sensor_adr[
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "S_nail")]

    def _sample_layout(self, rng):
        pos = self._base_model.body_pos[self.board_body].copy()
        pos[2] = rng.uniform(low=0.1, high=0.25)
        return {"board_pos": pos}

    def _apply_layout(self, model, state):
        model.body_pos[self.board_body] = state["board_pos"]

    def get_state(self, model, data):
        return {"qpos": data.qpos.copy(), "qvel": data.qvel.copy(),
                "board_pos": model.body_pos[self.board_body].copy()}

    def _mdp_fields(self, model, data):
        adr = self.nail_sensor_adr
        return {"qpos": data.qpos, "qvel": data.qvel, "palm": data.site_xpos[self.grasp_site],
                "hammer": data.xpos[self.obj_body], "hammer_mat": data.xmat[self.obj_body],
                "nail": data.site_xpos[self.target_site], "head": data.site_xpos[self.tool_site],
                "goal": data.site_xpos[self.goal_site], "impact": data.sensordata[adr:adr + 1]}

    def _observe_rows(self, rows):
        c = self._columns(rows)
        return np.concatenate([c["qpos"][:, :-6], np.clip(c["qvel"][:, -6:], -1.0, 1.0),
                               c["palm"], c["hammer"], _mat2euler_rows(c["hammer_mat"]),
                               c["nail"], np.clip(c["impact"], -1.0, 1.0)], axis=1)

    def dense_reward_rows(self, rows):
        c = self._columns(rows)
        hammer, head, nail = c["hammer"], c["head"], c["nail"]
        goal_distance = _norm3(nail - c["goal"])
        reward = -0.1 * _norm3(c["palm"] - hammer)  # take hand to hammer
        reward = reward - _norm3(head - nail)  # take hammer head to nail
        reward = reward - 10 * goal_distance  # make nail go inside
        reward = reward - 1e-2 * np.sqrt(np.square(c["qvel"]).sum(axis=1))  # velocity penalty
        reward = reward + _where((hammer[:, 2] > 0.04) & (head[:, 2] > 0.04), 2.0)
        reward = reward + _where(goal_distance < 0.020, 25.0)
        reward = reward + _where(goal_distance < 0.010, 75.0)
        return reward, goal_distance < 0.01


class Pen(Task):
    """Rotate the pen in hand to the target orientation."""

    name = "pen"
    gymnasium_id = "AdroitHandPen-v1"
    obs_dim = 45
    act_dim = 24
    state_shapes: ClassVar = {"qpos": (30,), "qvel": (30,), "desired_orien": (4,)}
    reward_mask_start = 30
    augmentation = None  # orientation goal: z-rotation would need quaternion handling
    obs_fields: ClassVar = {"hand_qpos": slice(0, 24), "pen_pos": slice(24, 27),
                            "pen_qvel": slice(27, 33), "pen_orientation": slice(33, 36),
                            "desired_orientation": slice(36, 39),
                            "pen_to_target": slice(39, 42), "orientation_error": slice(42, 45)}
    demo_plot_fields: ClassVar = {"object_target_distance": ("pen_to_target", "norm")}

    def _cache_ids(self, model):
        super()._cache_ids(model)
        self.target_body = self._body(model, "target")
        self.obj_body = self._body(model, "Object")
        self.eps_ball_site = self._site(model, "eps_ball")
        self.obj_top, self.obj_bottom = self._site(model, "object_top"), self._site(model, "object_bottom")
        self.tar_top, self.tar_bottom = self._site(model, "target_top"), self._site(model, "target_bottom")
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        # Rigid bodies: the site distances are constants (gymnasium computes them at reset).
        self.pen_length = float(np.linalg.norm(data.site_xpos[self.obj_top] - data.site_xpos[self.obj_bottom]))
        self.tar_length = float(np.linalg.norm(data.site_xpos[self.tar_top] - data.site_xpos[self.tar_bottom]))

    @staticmethod
    def goal_euler(quat: np.ndarray) -> np.ndarray:
        """The (x, y) Euler angles a goal orientation `desired_orien` (w, x, y, z) was
        sampled with (gymnasium-robotics' convention; z is 0)."""
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
        return _mat2euler_rows(mat[None])[0, :2]

    def _sample_layout(self, rng):
        euler = np.zeros(3)
        euler[0] = rng.uniform(low=-1, high=1)
        euler[1] = rng.uniform(low=-1, high=1)
        return {"desired_orien": _euler2quat(euler)}

    def _apply_layout(self, model, state):
        model.body_quat[self.target_body] = state["desired_orien"]

    def get_state(self, model, data):
        return {"qpos": data.qpos.copy(), "qvel": data.qvel.copy(),
                "desired_orien": model.body_quat[self.target_body].copy()}

    def _mdp_fields(self, model, data):
        site = data.site_xpos
        return {"qpos": data.qpos, "qvel": data.qvel, "obj": data.xpos[self.obj_body],
                "ball": site[self.eps_ball_site], "obj_top": site[self.obj_top],
                "obj_bottom": site[self.obj_bottom], "tar_top": site[self.tar_top],
                "tar_bottom": site[self.tar_bottom]}

    def _orientations(self, c: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        obj_orien = (c["obj_top"] - c["obj_bottom"]) / self.pen_length
        desired = (c["tar_top"] - c["tar_bottom"]) / self.tar_length
        return obj_orien, desired

    def _observe_rows(self, rows):
        c = self._columns(rows)
        obj_orien, desired = self._orientations(c)
        return np.concatenate([c["qpos"][:, :-6], c["obj"], c["qvel"][:, -6:], obj_orien, desired,
                               c["obj"] - c["ball"], obj_orien - desired], axis=1)

    def dense_reward_rows(self, rows):
        c = self._columns(rows)
        obj = c["obj"]
        goal_distance = _norm3(obj - c["ball"])
        similarity = _dot3(*self._orientations(c))
        near = goal_distance < 0.075
        reward = -goal_distance + similarity
        reward = reward + _where(near & (similarity > 0.9), 10.0)
        reward = reward + _where(near & (similarity > 0.95), 50.0)
        reward = reward - _where(obj[:, 2] < 0.075, 5.0)  # dropped the pen
        return reward, near & (similarity > 0.95)

    def goals_from_observations(self, observations):
        fields = self.obs_fields
        distance = np.linalg.norm(observations[:, fields["pen_to_target"]], axis=1)
        similarity = np.einsum("ij,ij->i", observations[:, fields["pen_orientation"]],
                               observations[:, fields["desired_orientation"]])
        return (distance < 0.075) & (similarity > 0.95)


# ====================================================================== registry
_TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (Relocate, Door, Hammer, Pen)}
_DEFAULTS: dict[str, dict[str, Any]] = {
    "relocate": {},
    "door": {},
    "hammer": {},
    "pen": {"horizon": HORIZONS["pen"], "success_steps": 20},
}


def task_class(name: str) -> type[Task]:
    """The task's class (its MDP facts as class attributes) without building a model."""
    if name not in _TASKS:
        raise KeyError(f"unknown task {name!r}; expected one of {', '.join(_TASKS)}")
    return _TASKS[name]


def task_names() -> tuple[str, ...]:
    return tuple(_TASKS)


def default_config(name: str) -> TaskConfig:
    """The task's default MDP settings."""
    if name not in _TASKS:
        raise KeyError(f"unknown task {name!r}; expected one of {', '.join(_TASKS)}")
    return TaskConfig(name=name, **_DEFAULTS[name])


def load(name: str, **overrides: Any) -> Task:
    """Build a task from its default config with field overrides (unknown fields raise)."""
    config = default_config(name)
    allowed = set(TaskConfig.model_fields) - {"name"}
    bad = set(overrides) - allowed
    if bad:
        raise KeyError(f"unknown task setting(s) {sorted(bad)}; allowed: {sorted(allowed)}")
    return _TASKS[name](config.replace(**overrides))
