"""hammer's PSO energy (`HammerEnergy`, weights in `HammerEnergyConfig`; the terms are in
backend.retarget.energies's docstring): a firm grasp of the handle that holds against the
strike.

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
    RampDistance,
    Weight,
)
from backend.sim.tasks import Task

if TYPE_CHECKING:  # PSOConfig lives with the swarm, which imports this module
    from backend.retarget.pso import PSOConfig


class HammerEnergyConfig(HandleGripConfig):
    """hammer's E_task weights and proximity rule (see backend.retarget.energies); the
    defaults not set here are `HandleGripConfig`'s."""

    activation_distance: float = Field(0.08, gt=0.0, le=0.5)
    """PSO runs while the palm is within this of the handle's axis, metres."""
    grasp_ramp_m: tuple[RampDistance, RampDistance] = (0.06, 0.035)
    """Palm–handle distances over which the grasp terms fade in, metres (start > full; the
    DAPG hammer policy's grasp site arrives 3.4–4.2 cm from the handle's axis)."""
    w_progress: Weight = 1.0
    """Nail driven over the step (negative energy)."""
    w_slip: Weight = 0.25
    """Hammer motion relative to the palm (relocate's weight): the strike's reaction is what
    turns the hammer in a weak grip."""
    w_seat: Weight = 1.0
    """The handle moving towards (negative energy) or away from the palm over the step: the
    fingers that pull a handle lying on the table up into the palm make the grasp that holds
    (with the palm a few mm from its axis); one that stays on the table slips out at the
    lift."""
    grip_force_n: float = Field(12.0, gt=0.0, le=1000.0)
    """Hand–hammer normal force that counts as a firm grip, newtons (relocate's: the hammer
    weighs 2.5 N, its centre of mass 11 cm from the handle's centre towards the head)."""
    # The four scales below divide their terms: positive.
    progress_m: float = Field(0.001, gt=0.0, le=0.1)
    """Nail travel over one step that is worth one unit of energy, metres."""
    seat_m: float = Field(0.005, gt=0.0, le=0.1)
    """Palm–handle distance change over one step that is worth one unit of seat, metres."""
    slip_speed_mps: float = Field(0.1, gt=0.0, le=10.0)
    """Relative speed of the hammer's handle that is worth one unit of slip, m/s."""
    slip_spin_radps: float = Field(1.0, gt=0.0, le=100.0)
    """Relative angular speed of the hammer that is worth one unit of slip, rad/s."""


class HammerEnergy(HandEnergy):
    """hammer's E_task: hold the handle firmly, so that the strike drives the nail."""

    def __init__(self, task: Task, model: mujoco.MjModel, config: PSOConfig,
                 hammer: HammerEnergyConfig | None = None) -> None:
        self.config = config
        self.hammer = hammer or HammerEnergyConfig()
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "Object")
        handle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "handle")
        nail = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "nail_dir")
        if body < 0 or handle < 0 or nail < 0:
            raise ValueError(f"task {task.name!r} has no Object/handle/nail_dir for the "
                             "hammer energy")
        super().__init__(task, model, [body])
        self.body = body
        self.handle = CapsuleHandle(model, handle)
        self.palm_body = int(model.site_bodyid[self.palm_site])
        self.nail_qpos = int(model.jnt_qposadr[nail])

    def anchor(self, data: mujoco.MjData) -> np.ndarray:
        """The handle's centre (the hammer's origin), world (a view)."""
        return data.xpos[self.body]

    def palm_distance(self, data: mujoco.MjData) -> float:
        """Palm (grasp site) to the handle's axis, metres."""
        return float(self.handle.axis_distance(data, data.site_xpos[self.palm_site][None])[0])

    def active(self, data: mujoco.MjData) -> bool:
        """hammer's rule: PSO while the palm is within activation_distance of the handle."""
        return self.palm_distance(data) < self.hammer.activation_distance

    def finger_gaps(self, data: mujoco.MjData, anchor: np.ndarray) -> np.ndarray:
        """(5,) signed gap between each finger's nearest segment and the handle's surface, m.
        (`anchor` is unused: the handle's pose in `data` is what counts.)"""
        return self.capsule_gaps(data, self.handle)

    def relative_motion(self, model: mujoco.MjModel, data: mujoco.MjData
                        ) -> tuple[float, float]:
        """(speed m/s, angular speed rad/s) of the hammer relative to the palm, world frame."""
        hammer, palm = np.empty(6), np.empty(6)  # per call: particle threads share this object
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self.body, hammer, 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, self.palm_site, palm, 0)
        relative = (hammer - palm).tolist()
        return math.hypot(*relative[3:]), math.hypot(*relative[:3])

    def snapshot(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, float]:
        """(palm–handle distance, nail depth) now."""
        return self.palm_distance(data), float(data.qpos[self.nail_qpos])

    def components(self, model: mujoco.MjModel, data: mujoco.MjData,
                   target_gaps: np.ndarray, before: tuple[float, float]) -> dict[str, float]:
        """The E_task terms of a particle (see backend.retarget.energies)."""
        cfg = self.hammer
        distance0, nail0 = before
        distance = self.palm_distance(data)
        touched, force = self.touches(model, data)
        readiness = self.readiness(distance, cfg.grasp_ramp_m)
        speed, spin = self.relative_motion(model, data)
        slip = readiness * (speed / cfg.slip_speed_mps + spin / cfg.slip_spin_radps)
        driven = float(data.qpos[self.nail_qpos]) - nail0
        return {"gap": self.gap_error(target_gaps, cfg.squeeze_depth_m),
                "contact": self.contact_score(touched),
                "force": max(0.0, cfg.grip_force_n - force) / cfg.grip_force_n,
                "progress": -driven / cfg.progress_m, "slip": slip,
                "seat": (distance - distance0) / cfg.seat_m,
                "reach": 1.0 - readiness, "readiness": readiness}

    def task_energy(self, model: mujoco.MjModel, data: mujoco.MjData,
                    target_gaps: np.ndarray, before: tuple[float, float]) -> float:
        """E_task of a particle (see `components`)."""
        cfg = self.hammer
        c = self.components(model, data, target_gaps, before)
        grasp = cfg.w_gap * c["gap"] + cfg.w_contact * c["contact"] + cfg.w_force * c["force"]
        return (c["readiness"] * grasp + cfg.w_progress * c["progress"]
                + cfg.w_slip * c["slip"] + cfg.w_seat * c["seat"] + cfg.w_reach * c["reach"])
