"""pen's PSO energy: keep the pen in the hand while rotating it toward the goal orientation.

The interface is every task energy's (backend.retarget.energies): `GraspPSO` simulates each
particle one control step from the session's state and asks `task_energy` how good the
result is (lower is better) and `active` whether PSO should run at all.

The task (backend.sim.tasks.Pen) rewards the pen's orientation similarity to the goal,
s = o·d (o, d unit vectors along the pen and the target), near the goal position (the
`eps_ball` site: success needs ‖pen − eps_ball‖ < 0.075 m and s > 0.95 on more than 20
steps) and punishes a dropped pen (z < 0.075 m). The hand does not grasp the pen (the DAPG
policy rolls it on the fingers and palm, 0–4 contacts at a time), so the terms are about the
pen's motion, not a grip. Terms (after the particle's control step), each dimensionless:

    orient   w_orient 1.0   −(s after − s before) per 0.01: the fingers that turn the pen
                            toward the goal this step are better (0 at the goal: holding
                            it there costs nothing, losing it does)
    turn     w_turn 5.0     −d(o·d)/dt = −ω·(o × d) at the step's end, per 1/s: the pen
                            still turning toward the goal (the roll a particle starts
                            carries on after its one simulated step: weighted as five
                            steps of it, a look-ahead the one-step swarm lacks; on 20
                            benchmark episodes w_turn 1 / 5 / 10 / 20 gave 3 / 5 / 5 / 4
                            successes, without PSO 1)
    hold     w_hold 1.0     the pen's distance from the goal position beyond hold_radius_m
                            (0.05 m; success needs < 0.075), per cm: it stays in the hand
    drop     w_drop 1.0     the pen below the palm's grasp site by more than
                            drop_depth_m (0.06 m: it rests at the grasp site, the DAPG
                            policy's rolls sink it up to 5.7 cm), per cm: it is falling
                            off the hand
    slip     w_slip 0.1     the pen's linear velocity relative to the palm per 10 cm/s: a
                            rolled pen turns in place, a flung one flies (low: rotating it
                            moves its centre a little)
    contact  w_contact 0.2  −(0.4 thumb + 0.15 per finger + 0.1 palm touching the pen) / 1.1:
                            a pen nothing touches cannot be turned (low: the policy's own
                            rolls lift fingers off the pen)

    E_task = w_orient·orient + w_turn·turn + w_hold·hold + w_drop·drop + w_slip·slip
             + w_contact·contact

Proximity rule ("fingertips near the pen"): PSO runs while some finger (its middle, distal
or tip point) is within activation_distance (0.03 m) of the pen's surface (its axis segment
minus its radius) and the pen is within the task's success radius of its goal position, not
once the pen is lost (the swarm moves the fingers one step at a time: it cannot catch a
falling pen). The pen lies on the fingers from the start, so in practice PSO runs for
as long as the pen stays in the hand.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from pydantic import Field

from backend.core.settings_model import SettingsModel
from backend.retarget.energies.base import HandEnergy
from backend.sim.tasks import Task

if TYPE_CHECKING:  # PSOConfig lives with the swarm, which imports the energies
    from backend.retarget.pso import PSOConfig

class PenEnergyConfig(SettingsModel):
    """pen's E_task weights and proximity rule (see the module docstring)."""

    activation_distance: float = Field(0.03, gt=0.0, le=0.5)
    """PSO runs while some finger is within this of the pen's surface, metres."""
    goal_radius_m: float = Field(0.075, gt=0.0, le=0.5)
    """... and the pen within this of its goal position (the task's success radius), m."""
    hold_radius_m: float = Field(0.05, ge=0.0, le=0.5)
    """Pen–goal-position distance beyond which the hold term counts, metres."""
    drop_depth_m: float = Field(0.06, ge=0.0, le=0.5)
    """How far below the palm's grasp site the pen may sink before the drop term counts, m."""
    w_orient: float = Field(1.0, ge=0.0, le=1000.0)
    """Orientation progress toward the goal over the step (negative energy)."""
    w_hold: float = Field(1.0, ge=0.0, le=1000.0)
    """Pen leaving the goal position."""
    w_drop: float = Field(1.0, ge=0.0, le=1000.0)
    """Pen sinking below the palm."""
    w_slip: float = Field(0.1, ge=0.0, le=1000.0)
    """Pen's linear velocity relative to the palm."""
    w_contact: float = Field(0.2, ge=0.0, le=1000.0)
    """Missing hand–pen contact."""
    orient_per: float = Field(0.01, gt=0.0, le=1.0)
    """Orientation-similarity change over one step worth one unit of energy."""
    w_turn: float = Field(5.0, ge=0.0, le=1000.0)
    """The pen turning toward the goal at the step's end (negative energy)."""
    turn_per: float = Field(1.0, gt=0.0, le=100.0)
    """Rate of orientation-similarity change (1/s) worth one unit of energy."""


class PenEnergy(HandEnergy):
    """pen's E_task: turn the pen toward the goal orientation, keep it in the hand."""

    def __init__(self, task: Task, model: mujoco.MjModel, config: PSOConfig,
                 pen: PenEnergyConfig | None = None) -> None:
        self.config = config
        self.pen = pen or PenEnergyConfig()
        site = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
        self.obj_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "Object")
        self.top, self.bottom = site("object_top"), site("object_bottom")
        self.tar_top, self.tar_bottom = site("target_top"), site("target_bottom")
        self.goal_site = site("eps_ball")
        if min(self.obj_body, self.top, self.bottom, self.tar_top, self.tar_bottom,
               self.goal_site) < 0:
            raise ValueError(f"task {task.name!r} lacks the pen's Object body or its "
                             "object_top/object_bottom/target_top/target_bottom/eps_ball sites")
        super().__init__(task, model, [self.obj_body])
        # The pen's collision geom: the capsule the fingers roll (the others are visual).
        colliding = [g for g in np.flatnonzero(self.is_object)
                     if model.geom_contype[g] or model.geom_conaffinity[g]]
        if not colliding:
            raise ValueError(f"task {task.name!r}: the pen has no colliding geom")
        self.pen_radius = float(model.geom_size[colliding[0], 0])

    # ------------------------------------------------------------------ pieces
    def anchor(self, data: mujoco.MjData) -> np.ndarray:
        """The pen's centre, world (a view)."""
        return data.xpos[self.obj_body]

    def similarity(self, data: mujoco.MjData) -> float:
        """The task's orientation similarity o·d of the pen and the goal (1: aligned)."""
        o = data.site_xpos[self.top] - data.site_xpos[self.bottom]
        d = data.site_xpos[self.tar_top] - data.site_xpos[self.tar_bottom]
        return float(o @ d) / max(float(np.linalg.norm(o) * np.linalg.norm(d)), 1e-12)

    def _axis_distance(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Distance of points (N, 3) from the pen's axis segment, metres."""
        bottom = data.site_xpos[self.bottom]
        axis = data.site_xpos[self.top] - bottom
        length = float(np.linalg.norm(axis))
        axis = axis / max(length, 1e-12)
        rel = points - bottom
        along = np.clip(rel @ axis, 0.0, length)
        off = rel - along[:, None] * axis
        return np.sqrt(np.einsum("ij,ij->i", off, off))

    def finger_gaps(self, data: mujoco.MjData, anchor: np.ndarray) -> np.ndarray:
        """(5,) gap between each finger's nearest segment and the pen's surface, m
        (`anchor` is unused: the pen's pose in `data` is what counts)."""
        distance = self._axis_distance(data, self.finger_points(data))
        nearest = np.minimum.reduceat(distance, self._finger_starts)
        return nearest - (self.pen_radius + self._FINGER_RADIUS)

    def goal_distance(self, data: mujoco.MjData) -> float:
        """Pen centre to its goal position (the eps_ball site), metres."""
        return math.dist(data.xpos[self.obj_body].tolist(),
                         data.site_xpos[self.goal_site].tolist())

    def active(self, data: mujoco.MjData) -> bool:
        """pen's rule: some finger near the pen and the pen near its goal position."""
        cfg = self.pen
        if self.goal_distance(data) >= cfg.goal_radius_m:
            return False
        return bool(self.finger_gaps(data, self.anchor(data)).min() < cfg.activation_distance)

    def _relative_velocity(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        pen, palm = np.empty(6), np.empty(6)  # per call: particle threads share this object
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self.obj_body, pen, 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, self.palm_site, palm, 0)
        return pen[3:] - palm[3:]

    def turn_rate(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """d(o·d)/dt = ω·(o × d) of the pen now, 1/s (positive: turning toward the goal)."""
        velocity = np.empty(6)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self.obj_body,
                                 velocity, 0)
        o = data.site_xpos[self.top] - data.site_xpos[self.bottom]
        d = data.site_xpos[self.tar_top] - data.site_xpos[self.tar_bottom]
        o = o / max(float(np.linalg.norm(o)), 1e-12)
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        return float(velocity[:3] @ np.cross(o, d))

    def snapshot(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, ...]:
        """(orientation similarity,) now."""
        return (self.similarity(data),)

    def components(self, model: mujoco.MjModel, data: mujoco.MjData,
                   target_gaps: np.ndarray, before: tuple[float, ...]) -> dict[str, float]:
        """The E_task terms of a particle (see the module docstring); `target_gaps` is
        unused (the pen is rolled, not gripped)."""
        cfg = self.pen
        (similarity0,) = before
        sink = float(data.site_xpos[self.palm_site][2] - data.xpos[self.obj_body][2])
        touched, _ = self.touches(model, data)
        return {"orient": -(self.similarity(data) - similarity0) / cfg.orient_per,
                "turn": -self.turn_rate(model, data) / cfg.turn_per,
                "hold": max(0.0, self.goal_distance(data) - cfg.hold_radius_m) / 0.01,
                "drop": max(0.0, sink - cfg.drop_depth_m) / 0.01,
                "slip": math.hypot(*self._relative_velocity(model, data).tolist()) / 0.1,
                "contact": self.contact_score(touched)}

    def task_energy(self, model: mujoco.MjModel, data: mujoco.MjData,
                    target_gaps: np.ndarray, before: tuple[float, ...]) -> float:
        """E_task of a particle (see `components`)."""
        cfg = self.pen
        c = self.components(model, data, target_gaps, before)
        return (cfg.w_orient * c["orient"] + cfg.w_turn * c["turn"] + cfg.w_hold * c["hold"]
                + cfg.w_drop * c["drop"]
                + cfg.w_slip * c["slip"] + cfg.w_contact * c["contact"])
