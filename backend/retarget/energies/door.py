"""door's PSO energy (`DoorEnergy`, weights in `DoorEnergyConfig`; the terms are in
backend.retarget.energies's docstring).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from pydantic import Field

from backend.retarget.energies.base import (
    CapsuleHandle,
    HandEnergy,
    HandleGripConfig,
    Weight,
)
from backend.sim.tasks import Task

if TYPE_CHECKING:  # PSOConfig lives with the swarm, which imports this module
    from backend.retarget.pso import PSOConfig


class DoorEnergyConfig(HandleGripConfig):
    """door's E_task weights and proximity rule (see the module docstring); the defaults not
    set here are `HandleGripConfig`'s."""

    w_progress: Weight = 1.0
    """Latch turned and door opened over the step (negative energy)."""
    w_slip: Weight = 0.1
    """Handle motion relative to the palm (low: while the latch turns, palm and handle
    rotate about different axes and move apart a little even in a firm grip)."""
    grip_force_n: float = Field(8.0, gt=0.0, le=1000.0)
    """Hand–handle normal force that counts as a firm grip, newtons (the latch's friction
    loss is 5 N·m about an axis a few cm from the palm)."""
    progress_rad: float = Field(0.01, gt=0.0, le=1.0)
    """Latch/hinge rotation over one step that is worth one unit of energy, radians."""
    min_closure_rad: float = Field(0.35, ge=0.0, le=1.6)
    """PSO runs only while the tracked hand is at least this closed: the mean joint target of
    the four fingers' flexion joints (the handle posture's is 0.64 rad, the open hand's 0).
    A door is opened by letting go half-way through the pull; without the gate the swarm's
    grip terms held on to the handle the demonstrator was releasing (0: no gate)."""


class DoorEnergy(HandEnergy):
    """door's E_task: grip the lever handle, turn the latch, pull the door open."""

    def __init__(self, task: Task, model: mujoco.MjModel, config: PSOConfig,
                 door: DoorEnergyConfig | None = None) -> None:
        self.config = config
        self.door = door or DoorEnergyConfig()
        latch = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "latch")
        handle_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "S_handle")
        if latch < 0 or handle_site < 0:
            raise ValueError(f"task {task.name!r} has no latch/S_handle for the door energy")
        super().__init__(task, model, [latch])
        self.handle_site = handle_site
        self.min_closure_rad = self.door.min_closure_rad
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        # The bar the hand grips: the latch's capsule nearest the handle site.
        capsules = [g for g in np.flatnonzero(self.is_object)
                    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        self.bar = CapsuleHandle(model, min(capsules, key=lambda g: float(np.linalg.norm(
            data.geom_xpos[g] - data.site_xpos[handle_site]))))
        joint = lambda n: model.jnt_qposadr[  # noqa: E731
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
        self.latch_qpos, self.hinge_qpos = int(joint("latch")), int(joint("door_hinge"))

    def anchor(self, data: mujoco.MjData) -> np.ndarray:
        """The handle site (on the bar the fingers wrap), world (a view)."""
        return data.site_xpos[self.handle_site]

    def palm_distance(self, data: mujoco.MjData) -> float:
        """Palm (grasp site) to the bar's axis, metres."""
        return float(self.bar.axis_distance(data, data.site_xpos[self.palm_site][None])[0])

    def active(self, data: mujoco.MjData) -> bool:
        """door's rule: PSO while the palm is within activation_distance of the bar."""
        return self.palm_distance(data) < self.door.activation_distance

    def finger_gaps(self, data: mujoco.MjData, anchor: np.ndarray) -> np.ndarray:
        """(5,) signed gap between each finger's nearest segment and the bar's surface, m.
        (`anchor` is unused: the bar's pose in `data` is what counts.)"""
        return self.capsule_gaps(data, self.bar)

    def _relative_velocity(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        handle, palm = np.empty(6), np.empty(6)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, self.handle_site,
                                 handle, 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, self.palm_site, palm, 0)
        return handle[3:] - palm[3:]

    def snapshot(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, ...]:
        """(palm–bar distance, latch angle, hinge angle) now."""
        return (self.palm_distance(data), float(data.qpos[self.latch_qpos]),
                float(data.qpos[self.hinge_qpos]))

    def components(self, model: mujoco.MjModel, data: mujoco.MjData,
                   target_gaps: np.ndarray, before: tuple[float, ...]) -> dict[str, float]:
        """The E_task terms of a particle (see the module docstring)."""
        cfg = self.door
        distance0, latch0, hinge0 = before
        distance = self.palm_distance(data)
        touched, force = self.touches(model, data)
        readiness = self.readiness(distance, cfg.grasp_ramp_m)
        turned = (float(data.qpos[self.latch_qpos]) - latch0
                  + float(data.qpos[self.hinge_qpos]) - hinge0)
        relative = self._relative_velocity(model, data).tolist()
        slip = readiness * math.hypot(*relative) / 0.1 + max(0.0, distance - distance0) / 0.005
        return {"gap": self.gap_error(target_gaps, cfg.squeeze_depth_m),
                "contact": self.contact_score(touched),
                "force": max(0.0, cfg.grip_force_n - force) / cfg.grip_force_n,
                "progress": -turned / cfg.progress_rad, "slip": slip,
                "reach": 1.0 - readiness, "readiness": readiness}

    def task_energy(self, model: mujoco.MjModel, data: mujoco.MjData,
                    target_gaps: np.ndarray, before: tuple[float, ...]) -> float:
        """E_task of a particle (see `components`)."""
        cfg = self.door
        c = self.components(model, data, target_gaps, before)
        grasp = cfg.w_gap * c["gap"] + cfg.w_contact * c["contact"] + cfg.w_force * c["force"]
        return (c["readiness"] * grasp + cfg.w_progress * c["progress"]
                + cfg.w_slip * c["slip"] + cfg.w_reach * c["reach"])
