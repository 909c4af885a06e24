"""Task energies of the PSO grasp refinement: E_task per task, and when PSO is active.

`GraspPSO` (backend.retarget.pso) simulates each particle one control step from the session's
state and asks the task's energy object how good the result is (`task_energy`, lower is
better) and whether PSO should run at all (`active`: the task's proximity rule). Which class
serves which task is `backend.retarget.task_registry`'s business; every energy here has the
same interface:

    energy.palm_site, energy.anchor(data)           the palm and what it grasps (point, world)
    energy.active(data) -> bool                     the proximity rule
    energy.finger_gaps(data, anchor) -> (5,)        finger–surface gaps, metres
    energy.snapshot(model, data) -> tuple           what a particle's result is compared with
    energy.task_energy(model, data, gaps, before)   E_task of one simulated particle

**relocate** (`GraspEnergy`, weights in `PSOConfig`): close a firm grasp on the ball that
moves with the palm — finger gaps, contacts, grip force, slip; active while ‖palm − ball‖ <
`PSOConfig.activation_distance` (0.075 m, the thesis's rule).

**door** (`DoorEnergy`, weights in `DoorEnergyConfig`): grip the lever handle, turn the latch,
pull the door open. Terms (after the particle's control step), each dimensionless:

    gap       w_gap 1.0       per finger, the gap between its nearest segment and the
                              handle bar's surface (a capsule: distance to its axis segment
                              minus its radius), plus pressing deeper than squeeze_depth_m,
                              per cm, weighted mean (thumb double, little finger half)
    contact   w_contact 1.0   −(0.4 thumb + 0.15 per finger + 0.1 palm touching the latch
                              and handle) / 1.1
    force     w_force 1.0     shortfall of the hand–handle normal force from grip_force_n
                              (8 N), as a fraction of it
    progress  w_progress 1.0  −(latch turned + door opened over the step) per 0.01 rad:
                              the grip that passes the demonstrated turn and pull on to the
                              door is better than one the handle slides out of
    slip      w_slip 0.1      the handle's velocity relative to the palm per 10 cm/s (×
                              readiness) plus the handle receding from the palm per 5 mm
    reach     w_reach 1.0     1 − readiness: a hand not yet at the handle holds nothing (the
                              same for every particle of a step, as the swarm moves the
                              fingers only: it ranks states, not particles)

    E_task = readiness · (w_gap·gap + w_contact·contact + w_force·force)
             + w_progress·progress + w_slip·slip + w_reach·reach

readiness fades the grasp terms in from 0 at palm–bar distance grasp_ramp_m[0] (0.06 m) to
1 at grasp_ramp_m[1] (0.03 m from the bar's axis, about where a demonstrator's palm sits on
the handle: 2.7 cm in the DAPG human door demos), so the fingers do not close on a handle the
palm has not reached. Proximity rule: PSO runs while the palm (grasp site) is within
activation_distance (0.07 m) of the handle bar's axis segment — nearer a lever than any
point of it.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from backend.sim import constants as C
from backend.sim.tasks import Task

if TYPE_CHECKING:  # PSOConfig lives with the swarm, which imports this module
    from backend.retarget.pso import PSOConfig


class HandEnergy:
    """What every task energy measures on the hand: finger points, hand geom groups, the
    contacts and normal force between the hand and a set of object geoms."""

    # Finger groups of hand geoms: 0 palm/back of hand, 1 thumb, 2..5 index..little.
    _GROUP_PREFIX = (("th", 1), ("ff", 2), ("mf", 3), ("rf", 4), ("lfk", 5), ("lfp", 5),
                     ("lfm", 5), ("lfd", 5))
    # Points along each finger (thumb, index, middle, ring, little) that can touch the object.
    _FINGER_POINTS = (("thmiddle", "thdistal", "S_thtip"), ("ffmiddle", "ffdistal", "S_fftip"),
                      ("mfmiddle", "mfdistal", "S_mftip"), ("rfmiddle", "rfdistal", "S_rftip"),
                      ("lfmiddle", "lfdistal", "S_lftip"))
    _FINGER_WEIGHTS = np.array([2.0, 1.0, 1.0, 1.0, 0.5])  # the thumb opposes all the others
    _FINGER_RADIUS = 0.009  # bone axis to finger surface, metres

    def __init__(self, task: Task, model: mujoco.MjModel, object_bodies: list[int]) -> None:
        self.palm_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, C.GRASP_SITE)
        bodies, sites = [], []
        for finger, names in enumerate(self._FINGER_POINTS):
            for name in names:
                site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
                if site >= 0:
                    sites.append((finger, site))
                else:
                    bodies.append((finger, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)))
        self._point_bodies = np.array([b for _, b in bodies], dtype=int)
        self._point_sites = np.array([s for _, s in sites], dtype=int)
        point_finger = np.array([f for f, _ in bodies] + [f for f, _ in sites], dtype=int)
        # Points sorted by finger, so the nearest per finger is one minimum.reduceat.
        self._point_order = np.argsort(point_finger, kind="stable")
        fingers = point_finger[self._point_order]
        if set(fingers.tolist()) != set(range(len(self._FINGER_POINTS))):
            raise ValueError(f"task {task.name!r}: a finger of the hand has no points")
        self._finger_starts = np.flatnonzero(np.r_[True, fingers[1:] != fingers[:-1]])
        self.is_object = np.isin(model.geom_bodyid, object_bodies)
        forearm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "forearm")
        # The hand's bodies follow the forearm's in the tree; the task's objects may come
        # after them (door) or before (relocate), so they are excluded by name.
        hand_bodies = {b for b in range(forearm, model.nbody)
                       if self._in_subtree(model, b, forearm)}
        self.group = np.full(model.ngeom, -1)
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            if body not in hand_bodies:
                continue
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or ""
            group = 0
            for prefix, value in self._GROUP_PREFIX:
                if name.startswith(prefix):
                    group = value
            self.group[g] = group

    @staticmethod
    def _in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = int(model.body_parentid[body])
        return False

    def finger_points(self, data: mujoco.MjData) -> np.ndarray:
        """(P, 3) finger points, world, sorted by finger (see `_finger_starts`)."""
        points = np.concatenate([data.xpos[self._point_bodies], data.site_xpos[self._point_sites]])
        return points[self._point_order]

    def gap_error(self, gaps: np.ndarray, squeeze_depth_m: float) -> float:
        """The gap term: weighted mean of the gaps and of pressing deeper than the squeeze
        depth, per cm (each finger's error capped at 5 cm)."""
        error = np.maximum(gaps, 0.0) + np.maximum(-gaps - squeeze_depth_m, 0.0)
        return float(np.minimum(error, 0.05) @ self._FINGER_WEIGHTS) / (
            0.01 * float(self._FINGER_WEIGHTS.sum()))

    def touches(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[set[int], float]:
        """(hand groups touching the object, total hand–object normal force in newtons)."""
        touched: set[int] = set()
        force = 0.0
        wrench = np.empty(6)  # per call: particle threads share this object
        ncon = data.ncon
        if ncon:
            pairs = data.contact.geom[:ncon]
            first_obj = self.is_object[pairs[:, 0]]
            second_obj = self.is_object[pairs[:, 1]]
            other = np.where(first_obj, pairs[:, 1], pairs[:, 0])
            groups = self.group[other]
            for i in np.flatnonzero((first_obj ^ second_obj) & (groups >= 0)).tolist():
                touched.add(int(groups[i]))
                mujoco.mj_contactForce(model, data, i, wrench)
                force += abs(float(wrench[0]))
        return touched, force

    @staticmethod
    def contact_score(touched: set[int]) -> float:
        """−(0.4 thumb + 0.15 per finger + 0.1 palm) / 1.1: opposition is what holds."""
        fingers_touching = sum(1 for g in touched if g >= 2)
        return -(0.4 * (1 in touched) + 0.15 * fingers_touching + 0.1 * (0 in touched)) / 1.1

    @staticmethod
    def readiness(distance: float, ramp: tuple[float, float]) -> float:
        """0 beyond ramp[0] … 1 within ramp[1] (palm–object distance, metres)."""
        start, full = ramp
        return min(max((start - distance) / max(start - full, 1e-6), 0.0), 1.0)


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


@dataclass(frozen=True)
class DoorEnergyConfig:
    """door's E_task weights and proximity rule (see the module docstring)."""

    activation_distance: float = 0.07
    """PSO runs while the palm is within this of the handle bar's axis, metres."""
    grasp_ramp_m: tuple[float, float] = (0.06, 0.03)
    """Palm–handle distances over which the grasp terms fade in, metres."""
    w_gap: float = 1.0
    """Finger–handle gap term."""
    w_contact: float = 1.0
    """Missing-contact term."""
    w_force: float = 1.0
    """Grip-force term."""
    w_progress: float = 1.0
    """Latch turned and door opened over the step (negative energy)."""
    w_slip: float = 0.1
    """Handle motion relative to the palm (low: while the latch turns, palm and handle
    rotate about different axes and move apart a little even in a firm grip)."""
    w_reach: float = 1.0
    """Palm not yet at the handle (1 − readiness)."""
    squeeze_depth_m: float = 0.01
    """How far inside the handle's surface a finger target may lie before it counts as
    over-squeezing."""
    grip_force_n: float = 8.0
    """Hand–handle normal force that counts as a firm grip, newtons (the latch's friction
    loss is 5 N·m about an axis a few cm from the palm)."""
    progress_rad: float = 0.01
    """Latch/hinge rotation over one step that is worth one unit of energy, radians."""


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
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        # The bar the hand grips: the latch's capsule nearest the handle site.
        capsules = [g for g in np.flatnonzero(self.is_object)
                    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        self.bar = min(capsules, key=lambda g: float(np.linalg.norm(
            data.geom_xpos[g] - data.site_xpos[handle_site])))
        self.bar_radius = float(model.geom_size[self.bar, 0])
        self.bar_half = float(model.geom_size[self.bar, 1])
        joint = lambda n: model.jnt_qposadr[  # noqa: E731
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
        self.latch_qpos, self.hinge_qpos = int(joint("latch")), int(joint("door_hinge"))

    def anchor(self, data: mujoco.MjData) -> np.ndarray:
        """The handle site (on the bar the fingers wrap), world (a view)."""
        return data.site_xpos[self.handle_site]

    def _axis_distance(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Distance of points (N, 3) from the bar's axis segment, metres."""
        centre = data.geom_xpos[self.bar]
        axis = data.geom_xmat[self.bar].reshape(3, 3)[:, 2]
        rel = points - centre
        along = np.clip(rel @ axis, -self.bar_half, self.bar_half)
        off = rel - along[:, None] * axis
        return np.sqrt(np.einsum("ij,ij->i", off, off))

    def palm_distance(self, data: mujoco.MjData) -> float:
        """Palm (grasp site) to the bar's axis, metres."""
        return float(self._axis_distance(data, data.site_xpos[self.palm_site][None])[0])

    def active(self, data: mujoco.MjData) -> bool:
        """door's rule: PSO while the palm is within activation_distance of the bar."""
        return self.palm_distance(data) < self.door.activation_distance

    def finger_gaps(self, data: mujoco.MjData, anchor: np.ndarray) -> np.ndarray:
        """(5,) signed gap between each finger's nearest segment and the bar's surface, m.
        (`anchor` is unused: the bar's pose in `data` is what counts.)"""
        distance = self._axis_distance(data, self.finger_points(data))
        nearest = np.minimum.reduceat(distance, self._finger_starts)
        return nearest - (self.bar_radius + self._FINGER_RADIUS)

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
