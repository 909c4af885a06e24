"""relocate's PSO energy (`GraspEnergy`; see backend.retarget.energies for the interface).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from backend.retarget.energies.base import HandEnergy
from backend.sim.tasks import Task

if TYPE_CHECKING:  # PSOConfig lives with the swarm, which imports this module
    from backend.retarget.pso import PSOConfig


class GraspEnergy(HandEnergy):
    """relocate's E_task (see `components`); ids cached per model."""

    def __init__(self, task: Task, model: mujoco.MjModel, config: PSOConfig) -> None:
        self.config = config
        self.obj_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "Object")
        if self.obj_body < 0:
            raise ValueError(f"task {task.name!r} has no 'Object' body for the grasp energy")
        super().__init__(task, model, [self.obj_body])
        obj_geoms = np.flatnonzero(self.is_object)
        self.radius = float(model.geom_size[obj_geoms[0], 0]) if len(obj_geoms) else 0.035

    # ------------------------------------------------------------------ pieces
    def anchor(self, data: mujoco.MjData) -> np.ndarray:
        """The ball's centre (what the fingers close around), world (a view)."""
        return data.xpos[self.obj_body]

    def active(self, data: mujoco.MjData) -> bool:
        """The thesis's rule: PSO while ‖palm − ball‖ < activation_distance."""
        palm = data.site_xpos[self.palm_site]
        return bool(np.linalg.norm(palm - data.xpos[self.obj_body])
                    < self.config.activation_distance)

    def finger_gaps(self, data: mujoco.MjData, obj: np.ndarray) -> np.ndarray:
        """(5,) signed gap between each finger's nearest segment and the object surface, m
        (negative: the finger is inside the object, i.e. it would press on it)."""
        delta = self.finger_points(data) - obj
        distance = np.sqrt(np.einsum("ij,ij->i", delta, delta))
        nearest = np.minimum.reduceat(distance, self._finger_starts)
        return nearest - (self.radius + self._FINGER_RADIUS)

    def relative_velocity(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Linear velocity of the object relative to the palm's grasp site, world frame (3,)."""
        # Local buffers: the particle threads share this object (a shared scratch array was
        # a data race that made PSO results differ between runs with the same seed).
        obj, palm = np.empty(6), np.empty(6)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self.obj_body, obj, 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, self.palm_site, palm, 0)
        return obj[3:] - palm[3:]

    def snapshot(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, ...]:
        """What `components` compares against: (object, palm, relative velocity) now."""
        return (data.xpos[self.obj_body].copy(), data.site_xpos[self.palm_site].copy(),
                self.relative_velocity(model, data))

    def components(self, model: mujoco.MjModel, data: mujoco.MjData,
                   target_gaps: np.ndarray, before: tuple[np.ndarray, ...]) -> dict[str, float]:
        """The E_task terms of a particle.

        `target_gaps` (5,) are `finger_gaps` of the particle's joint *targets* (forward
        kinematics: where the fingers are sent; one control step of simulation moves a finger
        only a fraction of the way, so the targets are what tells a grasp from an open hand);
        `data` is the simulation one control step after applying the particle; `before` is
        `snapshot` of the state it started from.

        gap: per finger, the target's gap to the object surface plus any pressing deeper
        than `squeeze_depth_m`, per cm, weighted mean (thumb double, little finger half);
        contact: −(0.4 thumb + 0.15 per finger + 0.1 palm touching) / 1.1 after the step;
        force: shortfall of the hand–object normal force from `grip_force_n`, as a fraction
        of it (a firm grip is enough; squeezing harder only risks pushing the ball out);
        slip: the object's velocity relative to the palm after the step once the hand is at
        it (× readiness: a held ball moves with the palm; fingers pushing it along the palm
        show here), plus the change of that velocity over the step (a squeeze accelerating
        it out of the hand, a knock before the grasp), both per 10 cm/s, plus its receding
        from the palm, per 5 mm;
        readiness: 0 beyond `grasp_ramp_m[0]` … 1 within `grasp_ramp_m[1]` (about where a
        held ball sits): the grasp terms (gap, contact, force) only count as the palm
        arrives, so the swarm does not close the fingers on a ball the hand has not reached
        yet (that pushes it away).
        """
        cfg = self.config
        obj = data.xpos[self.obj_body]
        palm = data.site_xpos[self.palm_site]
        gap = self.gap_error(target_gaps, cfg.squeeze_depth_m)
        touched, force = self.touches(model, data)
        obj0, palm0, relative0 = before
        # math on 3-vectors: numpy's per-call overhead is most of the cost of this function.
        distance = math.dist(palm.tolist(), obj.tolist())
        recede = max(0.0, distance - math.dist(palm0.tolist(), obj0.tolist()))
        readiness = self.readiness(distance, cfg.grasp_ramp_m)
        relative = self.relative_velocity(model, data).tolist()
        slip = (cfg.slip_speed_weight * readiness * math.hypot(*relative)
                + math.dist(relative, relative0.tolist())) / 0.1
        return {"gap": gap, "contact": self.contact_score(touched),
                "force": max(0.0, cfg.grip_force_n - force) / cfg.grip_force_n,
                "slip": slip + recede / 0.005, "readiness": readiness}

    def task_energy(self, model: mujoco.MjModel, data: mujoco.MjData,
                    target_gaps: np.ndarray, before: tuple[np.ndarray, ...]) -> float:
        """E_task of a particle (see `components`)."""
        cfg = self.config
        c = self.components(model, data, target_gaps, before)
        grasp = cfg.w_gap * c["gap"] + cfg.w_contact * c["contact"] + cfg.w_force * c["force"]
        return c["readiness"] * grasp + cfg.w_slip * c["slip"]
