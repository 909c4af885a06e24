"""Control modes: how retargeted joint targets become actuator commands (thesis 2.2.2, 5.1).

Both modes take the joint targets q* (actuator order: the arm's base joints — relocate 6,
door 4 — then 2 wrist, 22 fingers; `arm_actuators` tells them apart) and
their rate q̇* from the retargeter, and turn them into an action in [−1, 1] and the actuator
`ctrl` it stands for.

**Position** (default; the Adroit MDP as DAPG uses it). The Adroit position servos do not land
where they are told: the base actuators have gain 500 and bias −200, so a command c settles at
2.5·c before gravity pulls it down (measured: the vertical slide sagged 9 cm), and the finger
servos (gain 1) sag under gravity. The command therefore inverts the servo model, with
feed-forward and, on the arm, closed-loop correction::

    ctrl = (kp·q* + g(q) + d·q̇* + K·(q* − q) + D·(q̇* − q̇) + I) / gain

per joint (kp = −biasprm₁, gain = gainprm₀), where g is MuJoCo's bias force at the current
state (gravity, Coriolis), d the joint damping, K and D extra stiffness and damping on the
base and wrist (the servos alone lag a moving hand by centimetres) and I an integral of their
tracking error, which absorbs loads the model does not know (the held ball). The fingers get
neither: a finger blocked by the object should press as hard as the demonstrator's target
says (the servo's own compliance), not wind up.

**Velocity** (thesis 5.1: the demonstrator's motion applied as joint-velocity targets). It
drives the task's velocity-control MDP (`TaskConfig.control = "velocity"`, backend.sim.tasks:
velocity servos, force = kv·(ctrl − q̇)); the command is the demonstrator's joint velocity
plus a position-error term that keeps it from drifting, with gravity feed-forward::

    ctrl = clip(q̇* + k·(q* − q) + g(q)/kv, ±v_max),   action = ctrl / v_max

That MDP's observation also carries the hand's joint velocities (what the actuators act on):
`obs = [task observation (39 for relocate), qvel of the 24 hand joints WRJ1…THJ0]` → 63
for relocate, as in the thesis.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import mujoco
import numpy as np
from pydantic import Field

from backend.core.settings_model import SettingsModel
from backend.sim import constants as C
from backend.sim.env import Simulation

CONTROL_MODES = C.CONTROL_MODES


def arm_actuators(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(base slides, base hinges, wrist) boolean masks over the actuators: the joints that
    carry the hand, whichever of the six base joints the task's arm has."""
    joints = model.actuator_trnid[:, 0]
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "" for j in joints]
    base = np.isin(names, C.BASE_JOINTS)
    slides = base & (model.jnt_type[joints] == mujoco.mjtJoint.mjJNT_SLIDE)
    return slides, base & ~slides, np.isin(names, ("WRJ1", "WRJ0"))


class ControlMode(ABC):
    """Turns joint targets into actions for one simulation (one instance per session)."""

    name: ClassVar[str]

    def configure(self, sim: Simulation) -> None:
        """Read the simulation's actuators (called once per simulation, PSO forks included).
        Each mode drives the task's MDP of the same name (`TaskConfig.control`)."""
        task = sim.task
        if task.config.control != self.name:
            raise ValueError(f"{self.name} control drives the {self.name}-control MDP: load "
                             f"task {task.name!r} with control={self.name!r} (it has "
                             f"control={task.config.control!r})")
        self._dof = sim.model.jnt_dofadr[sim.model.actuator_trnid[:, 0]].copy()
        self._qpos = sim.model.jnt_qposadr[sim.model.actuator_trnid[:, 0]].copy()

    @abstractmethod
    def command(self, sim: Simulation, q_target: np.ndarray, qd_target: np.ndarray
                ) -> np.ndarray:
        """Action (nu,) in [−1, 1] for joint targets (nu,) and their rates (nu,)."""

    @abstractmethod
    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """The actuator ctrl an action stands for."""

    @abstractmethod
    def target_gain(self) -> np.ndarray:
        """d action / d joint target (nu,): how PSO turns target offsets into actions."""

    def reset(self) -> None:  # noqa: B027 - a mode without episode state keeps this no-op
        """Forget per-episode state (integrators)."""

    def apply(self, sim: Simulation, action: np.ndarray) -> None:
        """Advance `sim` one control step under `action`."""
        sim.apply_ctrl(self.action_to_ctrl(action))

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.name}


class PositionControlConfig(SettingsModel):
    """Settings of position control's servo compensation."""

    gravity_feedforward: bool = True
    """Add MuJoCo's bias force g(q) so the servos do not sag."""
    damping_feedforward: bool = True
    """Add joint damping × target rate so moving targets are not tracked late."""
    base_stiffness: float = Field(4.0, ge=0.0, le=50.0)
    """Extra stiffness of the base slides as a multiple of the servo's own kp (0 disables);
    the servos alone lag a moving hand by centimetres (stable up to ≥ 8 when measured)."""
    rotation_stiffness: float = Field(0.5, ge=0.0, le=50.0)
    """The same for the base hinges and the wrist. Lower: with ~0.5 kg·m² about a pivot half
    a metre behind the palm, a stiffer hinge oscillates at the 100 Hz control rate (2.5 did)."""
    base_damping_ratio: float = Field(0.9, ge=0.0, le=10.0)
    """Damping ratio of the stiffened base/wrist servo (sets the velocity-error gain)."""
    inertia_feedforward: bool = False
    """Add the base/wrist inertia × target acceleration. Off by default: differencing tracker
    targets twice turns millimetres of tracking noise into large force noise (measured:
    grasp-site error 7 → 42 mm at 3 mm tracking noise)."""
    integral_gain: float = Field(1.0, ge=0.0, le=100.0)
    """Integral gain on base and wrist tracking error, 1/s (0 disables)."""
    integral_limit: float = Field(0.1, ge=0.0, le=1.0)
    """Bound of the integral term as a fraction of each actuator's force range."""


class PositionControl(ControlMode):
    """The Adroit position servos with feed-forward and integral correction."""

    name = "position"

    def __init__(self, config: PositionControlConfig | None = None) -> None:
        self.config = config or PositionControlConfig()
        self._integral: np.ndarray | None = None

    def configure(self, sim: Simulation) -> None:
        super().configure(sim)
        m = sim.model
        self.gain = m.actuator_gainprm[:, 0].copy()
        self.kp = -m.actuator_biasprm[:, 1].copy()
        self.damping = m.dof_damping[self._dof].copy()
        self.low, self.high = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        self.act_mean = sim.task.act_mean
        self.act_rng = sim.task.act_rng
        self.dt = m.opt.timestep * sim.frame_skip
        # Feedback and integral on base + wrist: they carry the hand and
        # the load; fingers keep the servo's own compliance (see the module docstring).
        slides, hinges, wrist = arm_actuators(m)
        rotations = hinges | wrist
        self._integrated = slides | rotations
        mass = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, sim.data, mass)
        inertia = np.diag(mass)[self._dof]
        stiffness = np.zeros(m.nu)
        stiffness[slides] = self.config.base_stiffness
        stiffness[rotations] = self.config.rotation_stiffness
        self.k_fb = stiffness * self.kp
        total_k = self.kp + self.k_fb
        critical = 2.0 * np.sqrt(total_k * inertia)
        self.d_fb = np.where(self._integrated, np.maximum(
            self.config.base_damping_ratio * critical - self.damping, 0.0), 0.0)
        self.inertia = np.where(self._integrated, inertia, 0.0)
        self._prev_qd: np.ndarray | None = None
        self._integral_max = self.config.integral_limit * self.gain * (self.high - self.low)
        self._integral = np.zeros(m.nu)

    def reset(self) -> None:
        if self._integral is not None:
            self._integral[:] = 0.0
        self._prev_qd = None

    def command(self, sim: Simulation, q_target: np.ndarray, qd_target: np.ndarray
                ) -> np.ndarray:
        data = sim.data
        force = self.kp * q_target
        if self.config.gravity_feedforward:
            force = force + data.qfrc_bias[self._dof]
        if self.config.damping_feedforward:
            force = force + self.damping * qd_target
        if self.config.inertia_feedforward:
            if self._prev_qd is not None:
                force = force + self.inertia * (qd_target - self._prev_qd) / self.dt
            self._prev_qd = np.array(qd_target, dtype=np.float64)
        error = q_target - data.qpos[self._qpos]
        force = force + self.k_fb * error + self.d_fb * (qd_target - data.qvel[self._dof])
        if self.config.integral_gain > 0:
            self._integral += np.where(self._integrated,
                                       self.config.integral_gain * self.kp * error * self.dt, 0.0)
            np.clip(self._integral, -self._integral_max, self._integral_max, out=self._integral)
            force = force + self._integral
        # np.minimum/np.maximum: np.clip's dispatch costs more than the arithmetic here.
        ctrl = np.minimum(np.maximum(force / self.gain, self.low), self.high)
        return np.minimum(np.maximum((ctrl - self.act_mean) / self.act_rng, -1.0), 1.0)

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        return self.act_mean + np.minimum(np.maximum(action, -1.0), 1.0) * self.act_rng

    def target_gain(self) -> np.ndarray:
        return (self.kp + self.k_fb) / self.gain / self.act_rng

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.name, **self.config.to_dict()}


class VelocityControlConfig(SettingsModel):
    """Settings of velocity control's command (the servos themselves are the MDP's:
    backend.sim.velocity_servos.VELOCITY_SERVOS)."""

    position_gain: float = Field(20.0, ge=0.0, le=1000.0)
    """k in ctrl = q̇* + k (q* − q), 1/s: keeps the integrated motion on the targets."""
    gravity_feedforward: bool = True
    """Add g(q)/kv so the velocity servos hold their weight."""


class VelocityControl(ControlMode):
    """Velocity servos driven by the demonstrator's joint velocities (see module docstring)."""

    name = "velocity"

    def __init__(self, config: VelocityControlConfig | None = None) -> None:
        self.config = config or VelocityControlConfig()

    def configure(self, sim: Simulation) -> None:
        super().configure(sim)
        self.kv = sim.task.velocity_kv
        self.v_max = sim.task.act_rng  # symmetric ranges ±v_max: act_mean is 0
        # Steady state of kv·(ctrl − v) = damping·v: scale the wanted velocity up by this.
        self._damping_factor = 1.0 + sim.model.dof_damping[self._dof] / self.kv

    def command(self, sim: Simulation, q_target: np.ndarray, qd_target: np.ndarray
                ) -> np.ndarray:
        data = sim.data
        wanted = qd_target + self.config.position_gain * (q_target - data.qpos[self._qpos])
        ctrl = wanted * self._damping_factor
        if self.config.gravity_feedforward:
            ctrl = ctrl + data.qfrc_bias[self._dof] / self.kv
        return np.clip(ctrl / self.v_max, -1.0, 1.0)

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        return np.clip(action, -1.0, 1.0) * self.v_max

    def target_gain(self) -> np.ndarray:
        return self.config.position_gain * self._damping_factor / self.v_max

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.name, **self.config.to_dict()}


def make_control(mode: str, **settings: Any) -> ControlMode:
    """A control mode by name ('position' or 'velocity'), with config overrides."""
    if mode == "position":
        return PositionControl(PositionControlConfig.from_dict(settings))
    if mode == "velocity":
        return VelocityControl(VelocityControlConfig.from_dict(settings))
    raise ValueError(f"unknown control mode {mode!r}; expected one of {', '.join(CONTROL_MODES)}")


