"""The four Adroit tasks (relocate, door, hammer, pen) as MDP definitions over raw MuJoCo.

Each task = MJCF (from gymnasium-robotics) + actuator set-up + observation + the original DAPG
(mj_envs) dense reward + per-step goal + episode success rule + reset distribution + the DAPG
`init_state_dict` format. Observations and action scaling are identical to gymnasium-robotics
v1; the reward is mj_envs' (gymnasium-robotics 1.4.2 flips the sign of the palm-distance term
in relocate, door and hammer: not inherited here).

Each task also has a velocity-control variant (`TaskConfig.control = "velocity"`, thesis 5.1):
the same scene, reward and success rule, but every actuator is a velocity servo (force =
kv·(ctrl − q̇), an action of ±1 asks for ±v_max) and the observation adds the joint velocities
of the 24 hand actuators (wrist and fingers) after the v1 observation: relocate 39 → 63, as in
the thesis. Demos recorded with the retargeter's velocity control are episodes of this MDP.

A task object is stateless apart from cached ids: the per-episode randomisation lives in the
MjModel (body/site positions, as in mj_envs), so every simulation owns its own model copy
(`Task.new_model()`). Registry: `default_config(name)`, `load(name, **overrides)`.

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
class VelocityServos:
    """The velocity-control MDP's actuators (thesis 5.1), fixed so that recordings and
    policies of the same task meet the same servos."""

    time_constant_s: float = 0.01
    """kv = the joint's inertia at the model's rest pose (diagonal of M) / time constant."""
    v_max_base: float = 2.0
    """Velocity target of action ±1 on the arm's base joints, m/s or rad/s."""
    v_max_hand: float = 8.0
    """Velocity target of action ±1 on the wrist and finger joints, rad/s."""


VELOCITY_SERVOS = VelocityServos()


def _use_velocity_servos(model: mujoco.MjModel, servos: VelocityServos) -> np.ndarray:
    """Turn every actuator of `model` into a velocity servo in place; returns kv (nu,)."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    dof = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    damping = model.dof_damping[dof]
    # kv from the inertia, but never below twice the joint's passive damping: a servo weaker
    # than the damping (the base hinges: 20 N·m·s against kv ≈ 1) hardly moves.
    kv = np.maximum(np.diag(mass)[dof] / servos.time_constant_s, 2.0 * damping)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
             for j in model.actuator_trnid[:, 0]]
    v_max = np.where(np.isin(names, C.BASE_JOINTS), servos.v_max_base, servos.v_max_hand)
    # force = kv·ctrl − kv·q̇: MuJoCo's affine actuator with a bias on the joint velocity.
    model.actuator_gainprm[:, :3] = 0.0
    model.actuator_gainprm[:, 0] = kv
    model.actuator_biasprm[:, :3] = 0.0
    model.actuator_biasprm[:, 2] = -kv
    model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1] = -v_max, v_max
    model.actuator_ctrllimited[:] = 1
    model.actuator_forcelimited[:] = 0
    # Stiff velocity servos on the coupled arm are unstable under explicit Euler (the
    # effective inertia along some directions is far below the diagonal); implicitfast
    # integrates the servos' velocity feedback implicitly.
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return kv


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
            self.velocity_kv = _use_velocity_servos(self._base_model, VELOCITY_SERVOS)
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
    "pen": {"horizon": 100, "success_steps": 20},
}


@cache
def _load_xml(task: str) -> mujoco.MjModel:
    # Parsing the MJCF with its meshes costs ~0.1 s; later models are deep copies.
    return mujoco.MjModel.from_xml_path(str(C.task_xml(task)))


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
