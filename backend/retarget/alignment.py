"""Base alignment: where the robot hand's base goes, from the human wrist + knuckle pattern.

Three steps, each a small function or class:

1. `WorkspaceMapping` maps tracker-frame keypoints into the world (table) frame. The hand's
   *shape* is rotated into world axes and scaled by the demonstrator's calibration; the hand's
   *position* (its wrist) is mapped with a translation gain around two origins::

       wrist_w = world_origin + gain · R_tw (wrist_t − tracker_origin)
       p_w     = wrist_w + R_tw (p_t' − wrist_t)          (p_t' = calibrated landmark)

   Defaults: the tracker is an OpenCV-style camera facing the demonstrator (x image-right,
   y image-down, z away from the camera), so the demonstrator's right, forward and up are the
   camera's −x, −z, −y; world x right, y forward (away from the arm), z up. `tracker_origin`
   (0, 0, 0.5) is a hand held half a metre from the camera, `world_origin` the robot's wrist
   landmark with the base at zero, `gain` 1 (tracker metres = table metres). The Adroit base
   can then move ±0.25 m sideways, −0.3…+0.5 m forward and 0…0.2 m up (plus ±0.75 rad of
   rotation about each axis); targets beyond that are clamped.
2. `umeyama` — the least-squares similarity transform between two point sets.
3. `BaseKinematics` converts the aligned pose into the six base joint targets (ARTx, ARTy,
   ARTz slides then ARRx, ARRy, ARRz hinges of the `forearm` body) and clamps them to their
   ranges. A task whose arm lacks some of them (door: ARTz, ARRx, ARRy, ARRz only; hammer:
   ARRx, ARRy) keeps the six-vector with the missing joints fixed at 0; its pose is then
   fitted by least squares (`BaseKinematics.inverse` with an anchor), the palm's position
   before its orientation: the hand must get to the handle, its attitude may differ.
   An arm that cannot turn the forearm about every axis (hammer: its shoulder only pitches
   and yaws, ARRx and ARRy) cannot orient the hand with the base alone, so its wrist joins
   that fit (`WristKinematics`, WRJ1 and WRJ0; `BaseKinematics.fit`): the base puts the palm
   where the hand is, the wrist turns it as the hand is turned — a hammer's swing is mostly
   the wrist (the released DAPG hammer policy strikes with ARRy at its −0.3 limit and WRJ0
   at −0.3…−0.45). Arms that can turn the forearm every way keep the wrist straight (a hand
   tracker sees no forearm, so wrist flexion and base rotation cannot be told apart).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from backend.sim import constants as C


class AlignmentError(ValueError):
    """Point sets that do not define a transform (too few, degenerate, mismatched shapes)."""


def _det3(m: np.ndarray) -> float:
    """Determinant of a 3×3 matrix (np.linalg.det's overhead dominates at this size)."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True
            ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity transform dst ≈ s · R @ src + t (Umeyama 1991).

    src, dst: (N, 3) corresponding points, N ≥ 3 and not collinear.
    Returns (s, R (3, 3) proper rotation, t (3,)); s = 1 when `with_scale` is False.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise AlignmentError(f"umeyama needs two (N, 3) arrays, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise AlignmentError(f"umeyama needs at least 3 points, got {n}")
    mu_s, mu_d = src.sum(axis=0) / n, dst.sum(axis=0) / n
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(np.einsum("ij,ij->", xs, xs)) / n
    if var_s < 1e-18:
        raise AlignmentError("umeyama: source points coincide")
    cov = xd.T @ xs / n
    u, sigma, vt = np.linalg.svd(cov)
    if sigma[1] < 1e-12 * max(sigma[0], 1e-300):
        raise AlignmentError("umeyama: points are collinear; rotation is undefined")
    d = np.ones(3)
    if _det3(u) * _det3(vt) < 0:  # reflection → flip the weakest axis
        d[2] = -1.0
    rot = (u * d) @ vt
    scale = float(np.sum(sigma * d) / var_s) if with_scale else 1.0
    trans = mu_d - scale * rot @ mu_s
    return scale, rot, trans


# Camera facing the demonstrator → world: right = −x_cam, forward = −z_cam, up = −y_cam.
CAMERA_TO_WORLD = np.array([[-1.0, 0.0, 0.0],
                            [0.0, 0.0, -1.0],
                            [0.0, -1.0, 0.0]])


@dataclass
class WorkspaceMapping:
    """Tracker frame → world (table) frame; see the module docstring for the formula."""

    rotation: np.ndarray = field(default_factory=lambda: CAMERA_TO_WORLD.copy())
    """R_tw (3, 3): tracker axes expressed in world axes."""
    tracker_origin: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.5]))
    """Tracker-frame wrist position that maps to `world_origin`, metres."""
    world_origin: np.ndarray = field(default_factory=lambda: np.array([0.0, -0.27, 0.2]))
    """World position of the robot's wrist landmark with the base at zero, metres."""
    gain: float = 1.0
    """World metres of hand travel per tracker metre (the hand's size is not scaled by it)."""

    def __post_init__(self) -> None:
        self.rotation = np.asarray(self.rotation, dtype=np.float64)
        self.tracker_origin = np.asarray(self.tracker_origin, dtype=np.float64)
        self.world_origin = np.asarray(self.world_origin, dtype=np.float64)
        if self.rotation.shape != (3, 3) or not np.allclose(
                self.rotation @ self.rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(
                self.rotation) < 0:
            raise ValueError(f"workspace rotation must be a proper 3×3 rotation, got {self.rotation}")
        if not 0.0 < self.gain <= 10.0:
            raise ValueError(f"workspace gain must be in (0, 10], got {self.gain}")

    def to_world(self, keypoints: np.ndarray, wrist_index: int = 0) -> np.ndarray:
        """(21, 3) calibrated tracker-frame keypoints → (21, 3) world keypoints."""
        wrist_t = keypoints[wrist_index]
        wrist_w = self.world_origin + self.gain * self.rotation @ (wrist_t - self.tracker_origin)
        return wrist_w + (keypoints - wrist_t) @ self.rotation.T

    def to_tracker(self, world_keypoints: np.ndarray, wrist_index: int = 0) -> np.ndarray:
        """Inverse of `to_world` (used by teleoperation and the synthetic demonstrator)."""
        wrist_w = world_keypoints[..., wrist_index:wrist_index + 1, :]
        wrist_t = self.tracker_origin + ((wrist_w - self.world_origin) @ self.rotation) / self.gain
        return wrist_t + (world_keypoints - wrist_w) @ self.rotation

    def to_dict(self) -> dict[str, object]:
        return {"rotation": self.rotation.tolist(), "tracker_origin": self.tracker_origin.tolist(),
                "world_origin": self.world_origin.tolist(), "gain": self.gain}

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> WorkspaceMapping:
        return cls(**values)  # type: ignore[arg-type]


def euler_xyz(rot: np.ndarray) -> np.ndarray:
    """Intrinsic x-y-z angles (a, b, c) with rot = Rx(a) @ Ry(b) @ Rz(c); |b| < π/2 assumed."""
    # math on scalars: numpy's per-call overhead was a visible share of a ~1 ms control step.
    b = math.asin(min(max(float(rot[0, 2]), -1.0), 1.0))
    a = math.atan2(-float(rot[1, 2]), float(rot[2, 2]))
    c = math.atan2(-float(rot[0, 1]), float(rot[0, 0]))
    return np.array([a, b, c])


def rot_xyz(angles: np.ndarray) -> np.ndarray:
    """Rx(a) @ Ry(b) @ Rz(c), the inverse of `euler_xyz`."""
    a, b, c = angles
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    return np.array([
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ])


@dataclass(frozen=True)
class BasePose:
    """A base target: the six joint values and whether clamping changed them."""

    q: np.ndarray  # (6,) ARTx, ARTy, ARTz (m), ARRx, ARRy, ARRz (rad), clamped
    clamped: bool
    unclamped: np.ndarray  # (6,) what the alignment asked for
    wrist: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """(2,) WRJ1, WRJ0 (rad): 0 unless the wrist joins the fit (see `WristKinematics`)."""


WRIST_JOINTS = ("WRJ1", "WRJ0")


class WristKinematics:
    """The wrist's two hinges as rotations about fixed lines of the base-zero frame.

    With the base at zero and the wrist straight (the frame the hand's landmarks are given
    in), WRJ1 turns about the line (c1, a1) and WRJ0, which the palm carries, about (c0, a0);
    a point p of the palm goes to R1 (R0 (p − c0) + c0 − c1) + c1 (a product of
    exponentials: the distal joint first). Lines and ranges are read from the model.
    """

    def __init__(self, model: mujoco.MjModel, base_joints: np.ndarray) -> None:
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in WRIST_JOINTS]
        if min(ids) < 0:
            raise ValueError(f"model has no wrist joints {WRIST_JOINTS}")
        data = mujoco.MjData(model)
        data.qpos[:] = model.qpos0
        data.qpos[base_joints] = 0.0
        data.qpos[model.jnt_qposadr[ids]] = 0.0
        mujoco.mj_kinematics(model, data)
        self.centres = data.xanchor[ids].copy()  # (2, 3): WRJ1, WRJ0
        self.axes = data.xaxis[ids].copy()
        self.lower = model.jnt_range[ids, 0].copy()
        self.upper = model.jnt_range[ids, 1].copy()

    def transform(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Wrist angles (2,) → (R (3, 3), t (3,)): palm points p (base zero, wrist straight)
        go to R p + t."""
        r1 = rotation_exp(self.axes[0] * float(w[0]))
        r0 = rotation_exp(self.axes[1] * float(w[1]))
        c1, c0 = self.centres
        rot = r1 @ r0
        return rot, r1 @ (c0 - r0 @ c0 - c1) + c1


class BaseKinematics:
    """Forward and inverse kinematics of the Adroit base (the `forearm` body's joints).

    MuJoCo applies a body's joints in order in the body frame: the three slides move the body
    along its zero-pose axes, then the hinges compose intrinsically, so the forearm pose is
    p = p0 + R0 @ q[:3], R = R0 @ Rx(q3) @ Ry(q4) @ Rz(q5). With all six joints both
    directions are closed form. Joints a task's arm lacks (`present` False) stay at 0 (their
    range is [0, 0]); `actuated(q)` picks the present ones in model (actuator) order.
    """

    #: Position tolerance against orientation tolerance of the partial-base fit: 1 cm of palm
    #: position weighs as much as 0.3 rad of hand orientation (reaching the handle first).
    FIT_POSITION_M = 0.01
    FIT_ROTATION_RAD = 0.3
    FIT_ITERATIONS = 4
    FIT_WARM_ITERATIONS = 1  # see `fit` and `inverse`
    #: A warm step of `inverse` larger than this (m or rad) starts the fit over, cold.
    FIT_WARM_LIMIT = 0.5
    #: The RetargetConfig field holding this mount's palm-pose filter (a fixed wrist mount
    #: has its own: backend.retarget.wrist_mount).
    pose_filter_setting = "pose_filter"

    def __init__(self, model: mujoco.MjModel) -> None:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "forearm")
        if body < 0:
            raise ValueError("model has no 'forearm' body: not an Adroit arm-mounted hand")
        if model.body_parentid[body] != 0:
            raise ValueError("the forearm body must be a child of the world")
        self.p0 = model.body_pos[body].copy()
        rot0 = np.zeros(9)
        mujoco.mju_quat2Mat(rot0, model.body_quat[body])
        self.R0 = rot0.reshape(3, 3)
        ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
                        for n in C.BASE_JOINTS])
        self.present = ids >= 0
        if not self.present.any():
            raise ValueError(f"model has none of the base joints {C.BASE_JOINTS}")
        found = ids[self.present]
        if np.any(model.jnt_bodyid[found] != body):
            raise ValueError("base joints must belong to the forearm body")
        axes = np.vstack([np.eye(3), np.eye(3)])[self.present]
        if not np.allclose(model.jnt_axis[found], axes):
            raise ValueError("base joints must be slides then hinges along the body's x, y, z")
        self.qpos_index = model.jnt_qposadr[found].copy()
        self.lower = np.zeros(6)
        self.upper = np.zeros(6)
        self.lower[self.present] = model.jnt_range[found, 0]
        self.upper[self.present] = model.jnt_range[found, 1]
        self.complete = bool(self.present.all())
        self._cols = np.flatnonzero(self.present)
        self._hinge = self._cols >= 3
        self._inverse_damping = 1e-12 * np.eye(len(self._cols))
        # A forearm that cannot turn about every axis leaves the hand's orientation to the
        # wrist (see the module docstring); the others keep it straight.
        self.wrist: WristKinematics | None = None
        if not self.present[3:].all():
            self.wrist = WristKinematics(model, self.qpos_index)
            # `fit`'s unknowns: the present base joints then WRJ1, WRJ0 (which are hinges).
            cols = self._cols
            self._fit_layout = (cols, np.concatenate([self._hinge, [True, True]]),
                                np.concatenate([self.lower[cols], self.wrist.lower]),
                                np.concatenate([self.upper[cols], self.wrist.upper]))
            self._fit_damping = 1e-9 * np.eye(len(cols) + 2)

    @property
    def n_joints(self) -> int:
        """How many base joints (and base actuators) the arm has."""
        return int(self.present.sum())

    def actuated(self, q: np.ndarray) -> np.ndarray:
        """The present joints' values of a six-vector, in model order."""
        return q[self.present]

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (6,) → forearm (R (3, 3), p (3,)) in world."""
        return self.R0 @ rot_xyz(q[3:]), self.p0 + self.R0 @ q[:3]

    def inverse(self, rot: np.ndarray, pos: np.ndarray, anchor: np.ndarray | None = None,
                start: np.ndarray | None = None) -> np.ndarray:
        """Forearm world pose → unclamped base joints (6,).

        Closed form with all six joints. A partial base cannot reach every pose: then the
        joints it has are fitted (Gauss-Newton from the closed form's values, `FIT_*`) so
        that the point `anchor` (world, base zero; e.g. the palm centroid) lands where the
        pose puts it, and the orientation as near as that allows. `start` (6,), the previous
        frame's unclamped result, warm-starts the fit: `FIT_WARM_ITERATIONS` steps from there
        (its hinges wrapped into (−π, π]). A warm step that moves a joint by more than
        `FIT_WARM_LIMIT` means the hand jumped (tracking lost and found, a glitch): then the
        fit starts over from the closed form, since from far off Gauss-Newton can settle on
        the same rotation 2π away or another local minimum and stay there frame after frame.
        """
        if self.complete:
            return np.concatenate([self.R0.T @ (pos - self.p0), euler_xyz(self.R0.T @ rot)])
        if anchor is None:
            raise ValueError("a base without all six joints needs an anchor point to fit")
        local = self.R0.T @ (np.asarray(anchor) - self.p0)
        target_point = pos + rot @ local
        if start is not None:
            q = np.where(self.present, np.asarray(start, dtype=float), 0.0)
            q[3:] = (q[3:] + np.pi) % (2.0 * np.pi) - np.pi
            q, moved = self._fit_partial(q, rot, local, target_point, self.FIT_WARM_ITERATIONS)
            if moved <= self.FIT_WARM_LIMIT:
                return q
        q = np.concatenate([self.R0.T @ (pos - self.p0), euler_xyz(self.R0.T @ rot)])
        return self._fit_partial(np.where(self.present, q, 0.0), rot, local, target_point,
                                 self.FIT_ITERATIONS)[0]

    def _base_axes(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The hinges' rotations at q (6,) as (Rx·Ry, Rz) and the present joints' world axes
        (n, 3): the slides along R0's columns, the hinges as MuJoCo composes them (x, then y
        turned by x, then z turned by both), all through the forearm origin."""
        rx, ry, rz = (_axis_rotation(j, float(q[3 + j])) for j in range(3))
        rxy = rx @ ry
        axes = np.vstack([self.R0.T, self.R0[:, 0], self.R0 @ rx[:, 1],
                          self.R0 @ rxy[:, 2]])[self._cols]
        return rxy, rz, axes

    def _fit_partial(self, q: np.ndarray, rot: np.ndarray, local: np.ndarray,
                     target_point: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
        """`inverse`'s Gauss-Newton from q (6,, changed in place) → (q, the largest joint step
        of the first iteration)."""
        cols, hinge = self._cols, self._hinge
        first = 0.0
        # Gauss-Newton with the geometric Jacobian: one forward pose per iteration instead of
        # one per joint as by finite differences (a third of door's control step went there).
        for k in range(iterations):
            rxy, rz, axes = self._base_axes(q)
            r = self.R0 @ rxy @ rz
            p = self.p0 + self.R0 @ q[:3]
            point = p + r @ local
            phi = rotation_log(rot.T @ r)
            error = np.concatenate([(point - target_point) / self.FIT_POSITION_M,
                                    phi / self.FIT_ROTATION_RAD])
            jac = np.zeros((6, len(cols)))
            jac[:3] = np.where(hinge, _cross_rows(axes, point - p).T, axes.T) / self.FIT_POSITION_M
            # A hinge turns the orientation error E = rotᵀ r on the left by rotᵀ axis. Its log
            # moves by J_l⁻¹(log E) times that; J_l⁻ᵀ(φ) φ = φ, so the identity in its place
            # leaves the fixed point (Jᵀ error = 0) where it is (and, measured on door's
            # frames, the one warm step as exact).
            jac[3:] = np.where(hinge, rot.T @ axes.T, 0.0) / self.FIT_ROTATION_RAD
            # Normal equations (4 × 4 for door): lstsq's SVD cost more than the residual.
            delta = -np.linalg.solve(jac.T @ jac + self._inverse_damping, jac.T @ error)
            q[cols] += delta
            step = float(np.max(np.abs(delta)))
            if k == 0:
                first = step
            if step < 1e-6:
                break
        return q, first

    def align(self, rotation: np.ndarray, centroid: np.ndarray, robot_palm: np.ndarray, *,
              scale: float = 1.0, rms_m: float = 0.0, start: BasePose | None = None
              ) -> Alignment:
        """`base_target` for this arm (the interface the fixed wrist mount shares)."""
        return base_target(rotation, centroid, robot_palm, self, scale=scale, rms_m=rms_m,
                           start=start)

    def clamp(self, q: np.ndarray) -> BasePose:
        clamped = np.minimum(np.maximum(q, self.lower), self.upper)  # np.clip, cheaper
        return BasePose(q=clamped, clamped=bool(np.any(clamped != q)), unclamped=q.copy())

    def fit(self, rot: np.ndarray, pos: np.ndarray, anchor: np.ndarray,
            start: BasePose | None = None) -> BasePose:
        """Forearm world pose (as if the wrist were straight) → base and wrist joints, for an
        arm whose wrist joins the fit (`self.wrist`): its base joints and WRJ1, WRJ0 fitted
        together so that `anchor` (world, base zero) lands where the pose puts it and the
        palm's orientation is as near as that allows (`FIT_*` weights). Projected onto the
        joint ranges at every step: where the shoulder stops, the wrist does the rest.
        `start` (the previous frame's result) warm-starts it: `FIT_WARM_ITERATIONS` step
        then does (Gauss-Newton converges quadratically near the solution and a hand moves
        little between two frames: on a synthetic swing of up to 3 rad/s one step was as
        exact as two, at 0.28 instead of 0.46 ms on the loaded 2-core VM)."""
        wrist = self.wrist
        if wrist is None:
            raise ValueError("this arm's wrist stays straight: use inverse() and clamp()")
        if start is not None:
            q, w = start.q.copy(), start.wrist.copy()
        else:  # from the closed form's values of the joints it has (as `inverse` starts)
            q = np.concatenate([self.R0.T @ (pos - self.p0), euler_xyz(self.R0.T @ rot)])
            q = np.where(self.present, q, 0.0)
            w = np.zeros(2)
        local = self.R0.T @ (np.asarray(anchor) - self.p0)
        target_point = pos + rot @ local
        target_rot = rot @ self.R0.T  # palm-pattern orientation wanted (base zero → world)
        cols, hinge, lower, upper = self._fit_layout
        n = len(cols)

        # Gauss-Newton with the geometric Jacobian (every joint here is a hinge or a slide
        # of known axis): one residual per iteration, not one per joint as by differences.
        x = np.concatenate([q[cols], w])
        asked = x.copy()
        iterations = self.FIT_ITERATIONS if start is None else self.FIT_WARM_ITERATIONS
        for _ in range(iterations):
            q[cols], w = x[:n], x[n:]
            r1 = rotation_exp(wrist.axes[0] * float(w[0]))
            r0 = rotation_exp(wrist.axes[1] * float(w[1]))
            c1, c0 = wrist.centres
            w_rot = r1 @ r0
            rxy, rz, base_axes = self._base_axes(q)
            r_pattern = self.R0 @ rxy @ rz @ self.R0.T
            p = self.p0 + self.R0 @ q[:3]
            point = r_pattern @ (w_rot @ anchor + r1 @ (c0 - r0 @ c0 - c1) + c1 - self.p0) + p
            error = np.concatenate([(point - target_point) / self.FIT_POSITION_M,
                                    rotation_log(target_rot.T @ r_pattern @ w_rot)
                                    / self.FIT_ROTATION_RAD])
            # Each joint's axis in the world; a hinge moves the point about a line through
            # the forearm's origin (base) or the wrist's centres, a slide along its axis.
            axes = np.empty((n + 2, 3))
            axes[:n] = base_axes
            axes[n] = r_pattern @ wrist.axes[0]
            axes[n + 1] = r_pattern @ (r1 @ wrist.axes[1])
            through = np.empty((n + 2, 3))
            through[:n] = p
            through[n] = r_pattern @ (c1 - self.p0) + p
            through[n + 1] = r_pattern @ (r1 @ (c0 - c1) + c1 - self.p0) + p
            jac = np.empty((6, n + 2))
            jac[:3] = np.where(hinge, _cross_rows(axes, point - through).T, axes.T) / self.FIT_POSITION_M
            jac[3:] = np.where(hinge, target_rot.T @ axes.T, 0.0) / self.FIT_ROTATION_RAD
            # Normal equations (4 × 4 here): lstsq's SVD cost more than the rest of the step.
            asked = x - np.linalg.solve(jac.T @ jac + self._fit_damping, jac.T @ error)
            previous, x = x, np.minimum(np.maximum(asked, lower), upper)
            if float(np.max(np.abs(x - previous))) < 1e-5:
                break
        q[cols] = x[:n]
        unclamped = q.copy()
        unclamped[cols] = asked[:n]
        return BasePose(q=q, clamped=bool(np.any(x != asked)), unclamped=unclamped,
                        wrist=x[n:].copy())

    def transform_points(self, q: np.ndarray, ref_points: np.ndarray,
                         wrist: np.ndarray | None = None) -> np.ndarray:
        """Points given in world at base zero (N, 3) → where they are with base joints q
        (and, for an arm whose wrist joins the fit, the palm's points turned by the wrist
        angles `wrist` (2,) first)."""
        if wrist is not None and np.any(wrist):
            if self.wrist is None:
                raise ValueError("this arm's wrist stays straight; got wrist angles "
                                 f"{np.asarray(wrist).tolist()}")
            w_rot, w_trans = self.wrist.transform(wrist)
            ref_points = ref_points @ w_rot.T + w_trans
        rot, pos = self.forward(q)
        local = (ref_points - self.p0) @ self.R0  # into the forearm frame at zero
        return local @ rot.T + pos


@dataclass(frozen=True)
class Alignment:
    """The result of aligning one frame: base target and the human→reference transform."""

    base: BasePose
    rotation: np.ndarray  # (3, 3) robot reference frame → world
    translation: np.ndarray  # (3,)
    scale: float  # Umeyama's residual scale (≈1 after calibration), for diagnostics
    rms_m: float  # RMS residual of the palm pattern after the rigid fit

    def to_reference(self, world_points: np.ndarray) -> np.ndarray:
        """World points → the robot's base-zero frame (where finger IK works)."""
        return (world_points - self.translation) @ self.rotation


@dataclass(frozen=True)
class PalmFit:
    """The rigid placement of the robot's palm pattern onto the human's."""

    rotation: np.ndarray  # (3, 3) robot base-zero frame → world
    centroid: np.ndarray  # (3,) human palm-pattern centroid, world
    scale: float  # Umeyama's residual scale (≈1 after calibration), for diagnostics
    rms_m: float  # RMS residual of the pattern after the rigid fit


def fit_palm(human_palm: np.ndarray, robot_palm: np.ndarray) -> PalmFit:
    """Umeyama fit of the robot's base-zero palm pattern onto the human's ((N, 3) each).

    The translation is the rigid one (centroids coincide, scale 1) because the calibration
    already sized the human hand to the robot's; the fitted scale is kept for diagnostics.
    """
    scale, rot, _ = umeyama(robot_palm, human_palm, with_scale=True)
    centroid = human_palm.sum(axis=0) / len(human_palm)
    residual = (robot_palm - robot_palm.sum(axis=0) / len(robot_palm)) @ rot.T + centroid - human_palm
    rms = float(np.sqrt(np.einsum("ij,ij->", residual, residual) / len(residual)))
    return PalmFit(rotation=rot, centroid=centroid, scale=scale, rms_m=rms)


def base_target(rotation: np.ndarray, centroid: np.ndarray, robot_palm: np.ndarray,
                base: BaseKinematics, *, scale: float = 1.0, rms_m: float = 0.0,
                start: BasePose | None = None) -> Alignment:
    """The base joints that put the robot's palm pattern (base-zero, (N, 3)) at `centroid`
    with `rotation`, clamped to the base ranges (and the wrist's, where it joins the fit;
    `start`, the previous frame's pose, warm-starts that fit)."""
    anchor = robot_palm.mean(axis=0)
    trans = centroid - rotation @ anchor
    rot, pos = rotation @ base.R0, rotation @ base.p0 + trans
    if base.wrist is not None:
        pose = base.fit(rot, pos, anchor, start)
    else:
        pose = base.clamp(base.inverse(
            rot, pos, anchor=None if base.complete else anchor,
            start=None if start is None or base.complete else start.unclamped))
    return Alignment(base=pose, rotation=rotation, translation=trans, scale=scale, rms_m=rms_m)


def align_base(human_palm: np.ndarray, robot_palm: np.ndarray, base: BaseKinematics
               ) -> Alignment:
    """`fit_palm` then `base_target`: one frame's base target from the palm patterns."""
    fit = fit_palm(human_palm, robot_palm)
    return base_target(fit.rotation, fit.centroid, robot_palm, base, scale=fit.scale,
                       rms_m=fit.rms_m)


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    """The rotation by `angle` about coordinate axis 0, 1 or 2 (x, y, z)."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == 1:
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b for (N, 3) arrays (b may be one (3,) vector): np.cross's axis handling
    cost more than the products on a control step's few rows."""
    out = np.empty((len(a), 3))
    b = np.broadcast_to(b, a.shape)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def rotation_log(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix → rotation vector (3,) (axis × angle, angle in [0, π])."""
    cos = min(max((float(rot[0, 0] + rot[1, 1] + rot[2, 2]) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cos)
    vec = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-8:
        return 0.5 * vec
    if np.pi - angle < 1e-6:  # near π the antisymmetric part vanishes: use the diagonal
        axis = np.sqrt(np.maximum((np.diag(rot) + 1.0) / 2.0, 0.0))
        axis *= np.sign(vec + (vec == 0))
        return angle * axis / np.linalg.norm(axis)
    return angle * vec / (2.0 * np.sin(angle))


def rotation_exp(vec: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) → rotation matrix (Rodrigues)."""
    # Scalar math: numpy's per-call overhead was most of this function's cost, and the
    # wrist fit calls it twice per iteration.
    x, y, z = (float(v) for v in vec)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = x / angle, y / angle, z / angle
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                     [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                     [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])
