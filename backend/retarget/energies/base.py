"""What every task energy of the PSO grasp refinement measures on the hand (the shared base
of backend.retarget.energies): the finger points and their gaps, the hand's geoms by finger,
the contacts and normal force between the hand and the task's object, readiness, and the
distance to a capsule handle (door's lever bar, hammer's handle); and the field types and
checks the task energies' settings share.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from typing import Annotated, Self

import mujoco
import numpy as np
from pydantic import Field, model_validator

from backend.core.settings_model import ConfigError, SettingsModel
from backend.sim import constants as C
from backend.sim.tasks import Task

#: A term's weight in E_task (pen's weights have the same range, PSOConfig's too).
Weight = Annotated[float, Field(ge=0.0, le=1000.0)]
#: A palm–object distance of a grasp ramp, metres.
RampDistance = Annotated[float, Field(ge=0.0, le=0.5)]


def check_grasp_ramp(owner: str, ramp: tuple[float, float]) -> None:
    """ConfigError (naming `owner`'s grasp_ramp_m) unless `ramp` is (start > full): readiness
    fades in as the palm comes from `start` to `full`, so a ramp the other way round would
    be backwards."""
    start, full = ramp
    if not start > full:
        raise ConfigError(f"{owner}.grasp_ramp_m must be (start > full ≥ 0), got {ramp}",
                          "grasp_ramp_m")


class HandleGripConfig(SettingsModel):
    """The E_task settings every energy that grips a capsule handle has (door's lever bar,
    hammer's handle); each task's class adds its own terms and sets its defaults."""

    activation_distance: float = Field(0.07, gt=0.0, le=0.5)
    """PSO runs while the palm is within this of the handle's axis, metres."""
    grasp_ramp_m: tuple[RampDistance, RampDistance] = (0.06, 0.03)
    """Palm–handle distances over which the grasp terms fade in, metres (start > full)."""
    w_gap: Weight = 1.0
    """Finger–handle gap term."""
    w_contact: Weight = 1.0
    """Missing-contact term."""
    w_force: Weight = 1.0
    """Grip-force term."""
    w_progress: Weight = 1.0
    """The task's progress over the step (negative energy)."""
    w_reach: Weight = 1.0
    """Palm not yet at the handle (1 − readiness)."""
    squeeze_depth_m: float = Field(0.01, ge=0.0, le=0.1)
    """How far inside the handle's surface a finger target may lie before it counts as
    over-squeezing."""
    grip_force_n: float = Field(8.0, gt=0.0, le=1000.0)
    """Hand–handle normal force that counts as a firm grip, newtons."""

    @model_validator(mode="after")
    def _ramp_fades_in(self) -> Self:
        check_grasp_ramp(type(self).__name__, self.grasp_ramp_m)
        return self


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
    #: PSO's closure gate (`GraspPSO.active`): 0 = none; a task sets it from its config.
    min_closure_rad: float = 0.0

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

    def capsule_gaps(self, data: mujoco.MjData, capsule: CapsuleHandle) -> np.ndarray:
        """(5,) signed gap between each finger's nearest segment and a capsule's surface, m
        (negative: the finger would press into it)."""
        distance = capsule.axis_distance(data, self.finger_points(data))
        nearest = np.minimum.reduceat(distance, self._finger_starts)
        return nearest - (capsule.radius + self._FINGER_RADIUS)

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


class CapsuleHandle:
    """A capsule geom the hand grips (door's lever bar, hammer's handle): distances from its
    axis segment, which moves with its body."""

    def __init__(self, model: mujoco.MjModel, geom: int) -> None:
        if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_CAPSULE:
            raise ValueError(f"geom {geom} ({mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)!r}) "
                             "is not a capsule")
        self.geom = geom
        self.radius = float(model.geom_size[geom, 0])
        self.half_length = float(model.geom_size[geom, 1])

    def axis_distance(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Distance of points (N, 3) from the capsule's axis segment, metres."""
        centre = data.geom_xpos[self.geom]
        axis = data.geom_xmat[self.geom].reshape(3, 3)[:, 2]
        rel = points - centre
        along = np.clip(rel @ axis, -self.half_length, self.half_length)
        off = rel - along[:, None] * axis
        return np.sqrt(np.einsum("ij,ij->i", off, off))
