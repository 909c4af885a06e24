"""What every Adroit task's MDP is made of: its settings (`TaskConfig`) and the `Task` base.

A task = MJCF (from gymnasium-robotics) + actuator set-up + observation + the original DAPG
(mj_envs) dense reward + per-step goal + episode success rule + reset distribution + the DAPG
`init_state_dict` format; the four tasks fill in their parts in backend.sim.tasks, which is
also where callers get them (`load(name)`) and these names (re-exported).

Each task also has a velocity-control variant (`TaskConfig.control = "velocity"`, thesis 5.1):
the same scene, reward and success rule, but every actuator is a velocity servo
(backend.sim.velocity_servos) and the observation adds the joint velocities of the 24 hand
actuators (wrist and fingers) after the v1 observation: relocate 39 → 63, as in the thesis.
Demos recorded with the retargeter's velocity control are episodes of this MDP.

A task object is stateless apart from cached ids: the per-episode randomisation lives in the
MjModel (body/site positions, as in mj_envs), so every simulation owns its own model copy
(`Task.new_model()`).

Observations and rewards are computed from MDP rows: one row per simulation holding the MjData
quantities they read (`Task.mdp_views`). A batched sampler copies those views into a (B, k)
array and evaluates the formulas once per control step for its whole batch; `observe()` and
`reward()` on one simulation use the same functions on a batch of one. Every formula works
row by row (explicit 3-vector sums, per-row reductions), so a simulation's values do not
depend on the batch it is in — the samplers' same-seed-same-trajectory guarantee needs that.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cache
from typing import Any, ClassVar, Literal

import mujoco
import numpy as np
from pydantic import Field

from backend.core.settings_model import SettingsModel
from backend.sim import constants as C
from backend.sim.velocity_servos import VELOCITY_SERVOS, use_velocity_servos


class StateError(ValueError):
    """An init_state_dict that this task cannot accept (missing/unknown key, bad shape)."""


class TaskConfig(SettingsModel):
    """Settings of a task's MDP; the defaults are the DAPG / thesis values."""

    name: Literal[C.TASK_NAMES]
    """Task name: relocate, door, hammer or pen."""
    horizon: int = Field(200, ge=1, le=10_000)
    """Control steps per episode (DAPG: 200; pen 100)."""
    frame_skip: int = Field(C.FRAME_SKIP, ge=1, le=100)
    """Physics steps per control step (timestep 0.002 s → 100 Hz control)."""
    # Not bounded by the horizon: short smoke-test episodes then simply never succeed.
    success_steps: int = Field(25, ge=0, le=10_000)
    """An episode succeeds when the goal holds on more than this many steps (DAPG: 25; pen 20)."""
    reward_type: Literal["dense", "sparse"] = "dense"
    """`dense`: the original DAPG shaped reward; `sparse`: +10 on goal steps, −0.1 otherwise."""
    control: Literal[C.CONTROL_MODES] = "position"
    """Actuators: `position` servos (the Adroit MDP of DAPG and gymnasium-robotics) or
    `velocity` servos (thesis 5.1; the observation adds the 24 hand joint velocities, relocate
    63-d). Demos train only on the MDP they were recorded in (their `control_mode`)."""

    def succeeded(self, goal_steps: int) -> bool:
        """DESIGN's episode rule, the one place it is written: the goal held on more than
        `success_steps` steps of the episode."""
        return int(goal_steps) > self.success_steps


@dataclass(frozen=True)
class Augmentation:
    """Where the positional parts of a task's observation and action live, for z-rotation.

    `obs_vectors`: start indices of world-frame 3-vectors in the observation;
    `base_slides`: (obs index, action index, joint name) of base translation joints whose world
    axes are horizontal; `base_yaw`: (obs index, action index) of the base joint rotating about
    world z, or None.
    """

    obs_vectors: tuple[int, ...]
    base_slides: tuple[tuple[int, int, str], ...] = ()
    base_yaw: tuple[int, int] | None = None


class Task(ABC):
    """One Adroit task's MDP. Subclasses fill in the task-specific parts."""

    name: ClassVar[str]
    obs_dim: ClassVar[int]
    act_dim: ClassVar[int]
    #: The gymnasium-robotics v1 environment whose observations and actions this task shares
    #: (also the env of the D4RL Adroit datasets on Minari). Its reward differs: see the README.
    gymnasium_id: ClassVar[str]
    #: keys of the DAPG init_state_dict that set_state needs, with their shapes
    state_shapes: ClassVar[dict[str, tuple[int, ...]]]
    #: keys that DAPG/mj_envs also write into init_state_dict but which are derived (ignored)
    derived_state_keys: ClassVar[tuple[str, ...]] = ()
    #: AIRL state masking: the reward sees observation[reward_mask_start:] (thesis 4.4/5.5)
    reward_mask_start: ClassVar[int] = 30
    augmentation: ClassVar[Augmentation | None] = None
    #: whether observe() reads data.sensordata (then samplers keep MuJoCo's sensor stage on)
    observes_sensors: ClassVar[bool] = False
    #: Named parts of the observation (gymnasium-robotics v1 order): code outside the task
    #: asks for `obs_fields["palm_to_object"]`, never for an index range.
    obs_fields: ClassVar[dict[str, slice]]
    #: What a demo's plots show besides reward, goal and PSO activity: series name →
    #: (observation field, "norm" of the vector or its "value").
    demo_plot_fields: ClassVar[dict[str, tuple[str, str]]] = {}
    #: (obs field, or two fields subtracted) whose norm is the hand's distance to what it
    #: must grasp first (a take's reach time, backend/sim/quality.py); None: the hand
    #: starts holding it (pen).
    reach_fields: ClassVar[tuple[str, ...] | None] = None

    @classmethod
    def demo_series(cls, observations: np.ndarray) -> dict[str, np.ndarray]:
        """The task's plotted series of recorded observations (T, obs_dim), each (T,)."""
        if observations.ndim != 2 or observations.shape[1] < cls.obs_dim:
            return {}  # e.g. a velocity-control recording's extra columns come after these
        out = {}
        for series, (field, kind) in cls.demo_plot_fields.items():
            part = observations[:, cls.obs_fields[field]]
            out[series] = np.linalg.norm(part, axis=1) if kind == "norm" else part[:, 0]
        return out

    def __init__(self, config: TaskConfig) -> None:
        self.config = config
        self._base_model = self._load_model()
        joints = self._base_model.actuator_trnid[:, 0]
        names = [mujoco.mj_id2name(self._base_model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
                 for j in joints]
        #: dofs of the wrist and finger actuators (the arm's base joints excluded)
        self.hand_dofs = self._base_model.jnt_dofadr[joints[~np.isin(names, C.BASE_JOINTS)]]
        #: velocity servo gains (nu,), None under position control
        self.velocity_kv: np.ndarray | None = None
        if config.control == "velocity":
            self.velocity_kv = use_velocity_servos(self._base_model, VELOCITY_SERVOS)
            # The instance's observation grows by the hand's joint velocities (the class
            # attributes stay the v1 observation's).
            base_dim = type(self).obs_dim
            self.obs_dim = base_dim + self.hand_dofs.size
            self.obs_fields = {**type(self).obs_fields,
                               "hand_qvel": slice(base_dim, self.obs_dim)}
        self.act_mean = np.mean(self._base_model.actuator_ctrlrange, axis=1)
        self.act_rng = 0.5 * (self._base_model.actuator_ctrlrange[:, 1]
                              - self._base_model.actuator_ctrlrange[:, 0])
        self.init_qpos = self._base_model.qpos0.copy()
        self.init_qvel = np.zeros(self._base_model.nv)
        self._cache_ids(self._base_model)
        # Where each MDP field lives in a row (`mdp_views` order), and the row length.
        fields = self._all_mdp_fields(self._base_model, mujoco.MjData(self._base_model))
        self._mdp_layout: dict[str, slice] = {}
        start = 0
        for name, view in fields.items():
            self._mdp_layout[name] = slice(start, start + view.size)
            start += view.size
        self.mdp_size = start

    # ----------------------------------------------------------------- model
    def _load_model(self) -> mujoco.MjModel:
        model = _load_xml(self.name)
        model = copy.deepcopy(model)
        aid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
        # Same actuator gains as mj_envs / gymnasium-robotics: wrist kp 10, fingers kp 1.
        wr0, wr1 = aid("A_WRJ1"), aid("A_WRJ0")
        f0, f1 = aid("A_FFJ3"), aid("A_THJ0")
        model.actuator_gainprm[wr0:wr1 + 1, :3] = np.array([10, 0, 0])
        model.actuator_gainprm[f0:f1 + 1, :3] = np.array([1, 0, 0])
        model.actuator_biasprm[wr0:wr1 + 1, :3] = np.array([0, -10, 0])
        model.actuator_biasprm[f0:f1 + 1, :3] = np.array([0, -1, 0])
        return model

    def new_model(self, *, sensors: bool | None = True) -> mujoco.MjModel:
        """A private copy of the model: reset randomisation writes into it.

        `sensors=False` skips MuJoCo's sensor stage (65 touch sensors, ~20% of a free-hand
        step) — sensors never affect the dynamics; `None` keeps them only if the task's
        observation reads them (hammer's nail sensor). Samplers use None.
        """
        model = copy.deepcopy(self._base_model)
        if sensors is False or (sensors is None and not self.observes_sensors):
            model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
        return model

    @property
    def model(self) -> mujoco.MjModel:
        """The pristine model (read-only use: names, ranges, rendering)."""
        return self._base_model

    def _cache_ids(self, model: mujoco.MjModel) -> None:
        self.grasp_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, C.GRASP_SITE)

    def _site(self, model: mujoco.MjModel, name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)

    def _body(self, model: mujoco.MjModel, name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    # ----------------------------------------------------------------- control
    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """[-1, 1] action → actuator targets, exactly as gymnasium-robotics (clip, then affine)."""
        return self.act_mean + np.clip(action, -1.0, 1.0) * self.act_rng

    def unscale_ctrl(self, ctrl: np.ndarray) -> np.ndarray:
        """Inverse of scale_action (without clipping)."""
        return (np.asarray(ctrl) - self.act_mean) / self.act_rng

    # ----------------------------------------------------------------- state
    def sample_initial_state(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Draw a DAPG init_state_dict from the task's reset distribution.

        The draws happen in gymnasium-robotics' order, so `np.random.default_rng`-style
        generators seeded like gymnasium's give the same states as `env.reset(seed=…)`.
        """
        state = self._sample_layout(rng)
        state["qpos"] = self.init_qpos.copy()
        state["qvel"] = self.init_qvel.copy()
        return state

    @abstractmethod
    def _sample_layout(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The randomised scene part of the init state (object/target/door/board/orientation)."""

    def check_state(self, state: dict[str, Any]) -> dict[str, np.ndarray]:
        """Validate an init_state_dict; returns the required entries as float arrays."""
        if not isinstance(state, dict):
            raise StateError(f"init_state_dict must be a dict, got {type(state).__name__}")
        unknown = set(state) - set(self.state_shapes) - set(self.derived_state_keys)
        if unknown:
            raise StateError(
                f"{self.name}: unknown init_state_dict key(s) {sorted(unknown)}; "
                f"expected {sorted(self.state_shapes)}")
        out = {}
        for key, shape in self.state_shapes.items():
            if key not in state:
                raise StateError(f"{self.name}: init_state_dict is missing {key!r}")
            value = np.asarray(state[key], dtype=np.float64)
            if value.shape != shape:
                raise StateError(
                    f"{self.name}: init_state_dict[{key!r}] must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise StateError(f"{self.name}: init_state_dict[{key!r}] has non-finite values")
            out[key] = value
        return out

    def set_state(self, model: mujoco.MjModel, data: mujoco.MjData, state: dict[str, Any]) -> None:
        """Put a simulation into an init_state_dict (DAPG format) and run forward kinematics."""
        checked = self.check_state(state)
        mujoco.mj_resetData(model, data)
        self._apply_layout(model, checked)
        data.qpos[:] = checked["qpos"]
        data.qvel[:] = checked["qvel"]
        mujoco.mj_forward(model, data)

    @abstractmethod
    def _apply_layout(self, model: mujoco.MjModel, state: dict[str, np.ndarray]) -> None:
        """Write the scene part of the state into the model."""

    @abstractmethod
    def get_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """The current state in DAPG init_state_dict format (required keys only)."""

    # ----------------------------------------------------------------- MDP
    @abstractmethod
    def _mdp_fields(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """The MjData quantities the observation and reward read, as named 1-D views."""

    def _all_mdp_fields(self, model: mujoco.MjModel, data: mujoco.MjData
                        ) -> dict[str, np.ndarray]:
        fields = self._mdp_fields(model, data)
        if self.velocity_kv is not None:
            # A view of all of qvel (fancy indexing would copy); the observation picks the
            # hand's dofs. Door, hammer and pen already read qvel for their reward.
            fields.setdefault("qvel", data.qvel)
        return fields

    def mdp_views(self, model: mujoco.MjModel, data: mujoco.MjData) -> list[np.ndarray]:
        """Views into `data` whose concatenation is the simulation's MDP row. They stay valid
        as long as `data` lives (MuJoCo never reallocates its arrays), so a sampler takes
        them once and copies them after every step."""
        return list(self._all_mdp_fields(model, data).values())

    def mdp_row(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The simulation's current MDP row, shape (mdp_size,)."""
        return np.concatenate(self.mdp_views(model, data))

    def _columns(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The named fields of (B, mdp_size) rows, each (B, size)."""
        return {name: rows[:, where] for name, where in self._mdp_layout.items()}

    def observe_rows(self, rows: np.ndarray) -> np.ndarray:
        """Observations (B, obs_dim) of MDP rows (B, mdp_size): gymnasium-robotics v1's, then
        under velocity control the hand's joint velocities."""
        obs = self._observe_rows(rows)
        if self.velocity_kv is None:
            return obs
        qvel = rows[:, self._mdp_layout["qvel"]]
        return np.concatenate([obs, qvel[:, self.hand_dofs]], axis=1)

    @abstractmethod
    def _observe_rows(self, rows: np.ndarray) -> np.ndarray:
        """gymnasium-robotics v1's observations (B, v1 obs_dim) of MDP rows (B, mdp_size)."""

    @abstractmethod
    def dense_reward_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(DAPG dense rewards (B,), goal achieved on this step (B,) bool) of MDP rows."""

    def reward_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rewards of the configured type (B,), goals (B,)) of MDP rows."""
        dense, goal = self.dense_reward_rows(rows)
        if self.config.reward_type == "sparse":
            return np.where(goal, 10.0, -0.1), goal
        return dense, goal

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Observation of one simulation, identical to gymnasium-robotics v1."""
        return self.observe_rows(self.mdp_row(model, data)[None])[0]

    def dense_reward(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, bool]:
        """(DAPG dense reward, goal achieved on this step) of one simulation."""
        reward, goal = self.dense_reward_rows(self.mdp_row(model, data)[None])
        return float(reward[0]), bool(goal[0])

    def reward(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, bool]:
        """(reward of the configured type, goal achieved on this step) of one simulation."""
        reward, goal = self.reward_rows(self.mdp_row(model, data)[None])
        return float(reward[0]), bool(goal[0])

    def goals_from_observations(self, observations: np.ndarray) -> np.ndarray | None:
        """Per-step goal recomputed from recorded observations (T, obs_dim), or None where the
        observation does not determine it (hammer). Used for imported demos without goals."""
        return None

    def episode_success(self, goal_achieved: np.ndarray) -> bool:
        """DESIGN's episode rule: the goal held on more than `success_steps` steps."""
        return self.config.succeeded(int(np.sum(goal_achieved)))

    def object_position(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """World position of the manipulated object (for PSO, studio and reward maps)."""
        return data.xpos[self._body(model, "Object")].copy()

    def palm_position(self, data: mujoco.MjData) -> np.ndarray:
        return data.site_xpos[self.grasp_site].copy()


@cache
def _load_xml(task: str) -> mujoco.MjModel:
    # Parsing the MJCF with its meshes costs ~0.1 s; later models are deep copies.
    return mujoco.MjModel.from_xml_path(str(C.task_xml(task)))
