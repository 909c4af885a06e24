"""Finger inverse kinematics: landmark targets in the hand's frame → 22 finger joint angles.

`HandKinematics` is a kinematic-only copy of the Adroit hand (base, wrist and the object
removed, so the forearm is welded at its base-zero pose and the wrist is straight): its 21
`LANDMARK_FRAMES` are the robot's counterparts of the MediaPipe landmarks. It gives the robot
palm pattern for the base alignment and forward kinematics for the synthetic demonstrator.

`FingerIK` solves 16 position targets (each finger's middle joints and tip, the little finger's
knuckle) with `mink` (a maintained differential-IK library on MuJoCo, QP solver `daqp`) under
the joint limits, warm-started from the previous frame's solution so that one QP iteration
per frame tracks a moving hand. The 16 targets are one vectorised mink task (`LandmarkTask`)
instead of 16 `FrameTask`s, whose SE(3) bookkeeping cost ~0.3 ms per iteration. A hand-rolled
damped least-squares step would be about as fast but clips at the limits (DESIGN: accuracy
lost); mink keeps the limits inside the QP.

With the default solver (`daqp`) `FingerIK` assembles that QP itself — the same arrays by
the same operations as `mink.solve_ik` (tests compare the two bit for bit) — and calls daqp
directly: mink's and qpsolvers' generic assembly (task lists, stacking, the identity
Jacobian of the posture task, constraint and solution objects) took more than half of an IK
step (measured: 395 → 170 µs per frame). Other solvers go through `mink.solve_ik`.

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from ctypes import c_int

import daqp
import mink
import mujoco
import numpy as np
from pydantic import Field

from backend.core.settings_model import SettingsModel
from backend.retarget import keypoints as K
from backend.sim import constants as C
from backend.sim.tasks import Task

log = logging.getLogger(__name__)

# Robot frame of each MediaPipe landmark (index = landmark index).
LANDMARK_FRAMES: tuple[tuple[str, str], ...] = (
    ("palm", "body"),  # wrist: the WRJ0 axis at the base of the palm
    ("thbase", "body"), ("thhub", "body"), ("thdistal", "body"), ("S_thtip", "site"),
    ("ffknuckle", "body"), ("ffmiddle", "body"), ("ffdistal", "body"), ("S_fftip", "site"),
    ("mfknuckle", "body"), ("mfmiddle", "body"), ("mfdistal", "body"), ("S_mftip", "site"),
    ("rfknuckle", "body"), ("rfmiddle", "body"), ("rfdistal", "body"), ("S_rftip", "site"),
    ("lfknuckle", "body"), ("lfmiddle", "body"), ("lfdistal", "body"), ("S_lftip", "site"),
)

# Landmarks that are IK targets: everything that moves with the finger joints.
IK_TARGETS: tuple[int, ...] = (
    K.THUMB_MCP, K.THUMB_IP, K.THUMB_TIP,
    K.INDEX_PIP, K.INDEX_DIP, K.INDEX_TIP,
    K.MIDDLE_PIP, K.MIDDLE_DIP, K.MIDDLE_TIP,
    K.RING_PIP, K.RING_DIP, K.RING_TIP,
    K.PINKY_MCP, K.PINKY_PIP, K.PINKY_DIP, K.PINKY_TIP,
)
TIP_LANDMARKS = (K.THUMB_TIP, K.INDEX_TIP, K.MIDDLE_TIP, K.RING_TIP, K.PINKY_TIP)

# The 22 finger joints driven by IK (the wrist joints WRJ1/WRJ0 are held straight: a hand
# tracker sees no forearm, so wrist flexion and base rotation cannot be told apart).
FINGER_JOINTS = tuple(a[2:] for a in C.FINGER_ACTUATORS[2:])


class IKError(ValueError):
    """The IK solver found no step for these targets (the solver state is unchanged)."""


class IKConfig(SettingsModel):
    """Settings of the finger IK."""

    tip_cost: float = Field(1.0, gt=0.0, le=1000.0)
    """Weight of fingertip position targets."""
    joint_cost: float = Field(0.4, gt=0.0, le=1000.0)
    """Weight of intermediate-joint (PIP, DIP, thumb MCP/IP, little knuckle) targets."""
    posture_cost: float = Field(2e-5, ge=0.0, le=1000.0)
    """Pull towards the previous solution's neighbourhood (regularises redundant fingers)."""
    damping: float = Field(1e-5, ge=0.0, le=1000.0)
    """Levenberg-Marquardt damping of the QP."""
    iterations: int = Field(1, ge=1, le=1000)
    """QP iterations per frame (warm start makes one enough at 100 Hz)."""
    solver: str = Field("daqp", min_length=1, max_length=64)
    """QP solver: daqp (called directly, see the module docstring) or another qpsolvers
    backend, through mink."""


def _hand_only_spec(task: Task) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(C.task_xml(task.name)))
    for name in (*C.BASE_JOINTS, "WRJ1", "WRJ0"):
        joint = spec.joint(name)
        if joint is not None:  # door's and hammer's arms lack some base joints
            spec.delete(joint)
    # Everything but the arm (ball, door, hammer, nail board, table) goes: its joints would
    # be taken for the hand's.
    for body in list(spec.worldbody.bodies):
        if body.name != "forearm":
            spec.delete(body)
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    for tendon in list(spec.tendons):  # joint-coupling tendons reference the deleted wrist
        spec.delete(tendon)
    for actuator in list(spec.actuators):
        spec.delete(actuator)
    return spec


class HandKinematics:
    """Kinematic model of the hand with the base at zero and the wrist straight.

    `bone_scale` (body or site name → factor) lengthens individual bones, for hands with other
    proportions (the synthetic demonstrator); the retargeter uses the unscaled robot hand.
    Positions are world coordinates of the base-zero pose ("reference frame").
    """

    def __init__(self, task: Task, bone_scale: Mapping[str, float] | None = None) -> None:
        self.model = _hand_only_spec(task).compile()
        for name, factor in (bone_scale or {}).items():
            body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
            if body >= 0:
                self.model.body_pos[body] *= factor
                continue
            site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
            if site < 0:
                raise KeyError(f"bone_scale names {name!r}, which is no body or site of the hand")
            self.model.site_pos[site] *= factor
        self.data = mujoco.MjData(self.model)
        names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_JOINT, j)
                 for j in range(self.model.njnt)]
        if tuple(names) != FINGER_JOINTS:
            raise RuntimeError(f"hand-only model joints {names} differ from {FINGER_JOINTS}")
        self.lower = self.model.jnt_range[:, 0].copy()
        self.upper = self.model.jnt_range[:, 1].copy()
        self._frames = []
        for name, kind in LANDMARK_FRAMES:
            obj = mujoco.mjtObj.mjOBJ_BODY if kind == "body" else mujoco.mjtObj.mjOBJ_SITE
            self._frames.append((kind, mujoco.mj_name2id(self.model, obj, name)))
        self._body_rows = np.array([i for i, (k, _) in enumerate(self._frames) if k == "body"])
        self._body_ids = np.array([fid for k, fid in self._frames if k == "body"])
        self._site_rows = np.array([i for i, (k, _) in enumerate(self._frames) if k == "site"])
        self._site_ids = np.array([fid for k, fid in self._frames if k == "site"])
        self.rest = self.landmarks(np.zeros(self.model.nq))

    def landmarks(self, q: np.ndarray) -> np.ndarray:
        """Finger joints (22,) → the 21 landmark positions (21, 3), reference frame."""
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.read_landmarks(self.data)

    def read_landmarks(self, data: mujoco.MjData) -> np.ndarray:
        out = np.empty((K.NUM_LANDMARKS, 3))
        out[self._body_rows] = data.xpos[self._body_ids]
        out[self._site_rows] = data.site_xpos[self._site_ids]
        return out

    @property
    def palm_points(self) -> np.ndarray:
        """The wrist + knuckle pattern (len(PALM_POINTS), 3) at rest, for the base alignment."""
        return self.rest[list(K.PALM_POINTS)]

    def finger_lengths(self) -> dict[str, float]:
        """Sum of bone lengths per finger chain (pose independent), metres."""
        lengths = K.bone_lengths(self.rest)
        out = {}
        for finger, chain in K.FINGERS.items():
            bones = [i for i, (a, b) in enumerate(K.BONES) if a in chain and b in chain]
            out[finger] = float(lengths[bones].sum())
        return out


class LandmarkTask(mink.Task):
    """All 16 finger position targets as one mink task (k = 48).

    Equivalent to 16 position-only `mink.FrameTask`s but computed in one vectorised pass:
    the per-task SE(3) bookkeeping of FrameTask was most of the IK's time.
    """

    def __init__(self, hand: HandKinematics, costs: np.ndarray) -> None:
        super().__init__(cost=np.repeat(np.asarray(costs, dtype=np.float64), 3))
        model = hand.model
        frames = [LANDMARK_FRAMES[i] for i in IK_TARGETS]
        self._is_site = np.array([kind == "site" for _, kind in frames])
        self._ids = np.array([
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE if kind == "site"
                              else mujoco.mjtObj.mjOBJ_BODY, name) for name, kind in frames])
        self._bodies = np.where(self._is_site, model.site_bodyid[np.maximum(self._ids, 0)],
                                self._ids)
        self.targets = np.zeros((len(frames), 3))

    def positions(self, data: mujoco.MjData) -> np.ndarray:
        out = np.empty((len(self._ids), 3))
        # Bodies and sites are indexed separately: a site id may exceed the body count.
        out[~self._is_site] = data.xpos[self._ids[~self._is_site]]
        out[self._is_site] = data.site_xpos[self._ids[self._is_site]]
        return out

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        return (self.positions(configuration.data) - self.targets).reshape(-1)

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        model, data = configuration.model, configuration.data
        return self.jacobian_at(model, data, self.positions(data),
                                np.empty((3 * len(self._ids), model.nv)))

    def jacobian_at(self, model: mujoco.MjModel, data: mujoco.MjData, points: np.ndarray,
                    out: np.ndarray) -> np.ndarray:
        """The (48, nv) position Jacobian of the landmarks at `points` (their positions in
        `data`), written into `out` (C-contiguous, so each landmark's three rows are a
        contiguous block mj_jac can fill in place)."""
        for i, body in enumerate(self._bodies.tolist()):
            mujoco.mj_jac(model, data, out[3 * i:3 * i + 3], None, points[i], body)
        return out


def finger_qpos_index(model: mujoco.MjModel) -> np.ndarray:
    """qpos addresses of the 22 IK finger joints in a full task model."""
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in FINGER_JOINTS]
    if min(ids) < 0:
        raise ValueError("model lacks some Adroit finger joints")
    return model.jnt_qposadr[ids].copy()


class FingerIK:
    """Warm-started mink IK of the 16 finger targets (see the module docstring)."""

    def __init__(self, hand: HandKinematics, config: IKConfig | None = None, *,
                 direct: bool | None = None) -> None:
        """`direct`: assemble and solve the QP here (default: when the solver is daqp, the
        only one that path calls) rather than through `mink.solve_ik`."""
        self.hand = hand
        self.config = config or IKConfig()
        self.configuration = mink.Configuration(hand.model)
        cfg = self.config
        costs = [cfg.tip_cost if i in TIP_LANDMARKS else cfg.joint_cost for i in IK_TARGETS]
        self.landmarks = LandmarkTask(hand, np.array(costs))
        self.posture = mink.PostureTask(hand.model, cost=cfg.posture_cost)
        self.limits = [mink.ConfigurationLimit(hand.model)]
        self._direct = cfg.solver == "daqp" if direct is None else direct
        if self._direct and cfg.solver != "daqp":
            raise ValueError(f"the direct QP path solves with daqp, not {cfg.solver!r}")
        if self._direct:
            self._init_direct_qp()
        self.reset()

    def _init_direct_qp(self) -> None:
        """The parts of mink's QP that do not change between frames (see `_direct_step`)."""
        nv = self.hand.model.nv
        k = len(self.landmarks.cost)
        limit = self.limits[0]
        if limit.projection_matrix is None or len(limit.indices) != nv:
            raise RuntimeError("the hand-only model's joints must all be limited hinges")
        if self.landmarks.lm_damping or self.posture.lm_damping:
            raise RuntimeError("the direct QP path assumes tasks without LM damping")
        # The stacked weighted Jacobian [cost_L · J_L; cost_P · I] (filled every step from
        # the tasks' current costs, as mink does, so a changed cost is seen).
        self._weighted_jac = np.empty((k + nv, nv))
        self._eye = np.eye(nv)
        self._weighted_err = np.empty(k + nv)
        self._landmark_jac = np.empty((k, nv))
        self._G = np.vstack([limit.projection_matrix, -limit.projection_matrix])
        self._h = np.empty(2 * nv)
        self._blower = np.full(2 * nv, -1e30)
        self._sense = np.zeros(2 * nv, dtype=c_int)

    def _direct_step(self) -> np.ndarray:
        """One IK velocity: `mink.solve_ik(configuration, [landmarks, posture], 1.0, "daqp",
        damping, limits)`, assembled here with the same numpy operations in the same order
        (so the same bits) and solved by daqp without qpsolvers' wrapping."""
        configuration = self.configuration
        model, data, q = configuration.model, configuration.data, configuration.q
        landmarks, posture, limit = self.landmarks, self.posture, self.limits[0]
        k = len(landmarks.cost)
        points = landmarks.positions(data)
        jac = landmarks.jacobian_at(model, data, points, self._landmark_jac)
        weighted_jac, weighted_err = self._weighted_jac, self._weighted_err
        weighted_jac[:k] = landmarks.cost[:, None] * jac
        weighted_jac[k:] = posture.cost[:, None] * self._eye
        weighted_err[:k] = landmarks.cost * (-landmarks.gain * (points - landmarks.targets)
                                             .reshape(-1))
        # mj_differentiatePos of hinge joints is the plain difference.
        weighted_err[k:] = posture.cost * (-posture.gain * (q - posture.target_q))
        hessian = weighted_jac.T @ weighted_jac
        linear = -(weighted_err @ weighted_jac)
        # mink adds the tasks' Levenberg-Marquardt terms too; both are 0 here (lm_damping 0),
        # and damping + 0.0 is damping.
        nv = model.nv
        hessian.flat[:: nv + 1] += self.config.damping
        self._h[:nv] = limit.gain * (limit.upper - q)
        self._h[nv:] = limit.gain * (q - limit.lower)
        x, _, exitflag, _ = daqp.solve(hessian, linear, self._G, self._h, self._blower,
                                       self._sense)
        if exitflag <= 0:
            raise mink.NoSolutionFound("daqp")
        return x

    def reset(self, q: np.ndarray | None = None) -> None:
        """Restart from q (22,) (default: the open hand)."""
        q0 = np.zeros(self.hand.model.nq) if q is None else np.asarray(q, dtype=np.float64)
        self.q = np.clip(q0, self.hand.lower, self.hand.upper)
        self.configuration.update(self.q)

    def solve(self, targets: np.ndarray, *, iterations: int | None = None) -> np.ndarray:
        """targets: (16, 3) positions of the `IK_TARGETS` landmarks, reference frame.

        Returns the finger joints (22,), within limits; the solver state keeps them for the
        next frame's warm start.
        """
        if targets.shape != (len(IK_TARGETS), 3):
            raise ValueError(f"IK targets must have shape ({len(IK_TARGETS)}, 3), got {targets.shape}")
        self.landmarks.targets[:] = targets
        self.posture.set_target(self.q)
        tasks = [self.landmarks, self.posture]
        try:
            for _ in range(iterations or self.config.iterations):
                if self._direct:
                    velocity = self._direct_step()
                else:
                    velocity = mink.solve_ik(self.configuration, tasks, 1.0, self.config.solver,
                                             damping=self.config.damping, limits=self.limits)
                self.configuration.integrate_inplace(velocity, 1.0)
        except mink.MinkError as exc:
            self.configuration.update(self.q)  # back to the last accepted solution
            raise IKError(f"finger IK failed: {exc}") from exc
        # integrate_inplace can leave q a hair outside a limit; keep the contract exact (and
        # the next solve's start inside the limits, where mink has nothing to warn about).
        self.q = np.minimum(np.maximum(self.configuration.q, self.hand.lower), self.hand.upper)
        if not np.array_equal(self.q, self.configuration.q):
            self.configuration.update(self.q)
        return self.q.copy()

    def target_errors(self, targets: np.ndarray) -> np.ndarray:
        """Distance of each target landmark from its target at the current solution (16,)."""
        reached = self.hand.landmarks(self.q)[list(IK_TARGETS)]
        return np.linalg.norm(reached - targets, axis=1)
