"""The velocity-control MDP's actuators (thesis 5.1): every Adroit actuator as a velocity servo.

`TaskConfig.control = "velocity"` builds a task on these servos (backend.sim.task_base):
force = kv·(ctrl − q̇), an action of ±1 asks for ±v_max. They are fixed, not settings, so
that recordings and policies of the same task meet the same servos.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from backend.sim import constants as C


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


def use_velocity_servos(model: mujoco.MjModel, servos: VelocityServos) -> np.ndarray:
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
