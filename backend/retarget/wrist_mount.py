"""pen's embodiment: the hand on a fixed wrist mount, and which mount a task's hand has.

relocate, door and hammer carry the hand on an arm (some of the six base joints ARTx…ARRz of
the `forearm` body; `alignment.BaseKinematics`). pen's forearm is welded to the world: only
the wrist (WRJ1, then WRJ0) and the fingers move. `hand_mount(model)` picks the one the
model has, so the retargeter and the synthetic demonstrators need no task names.

**The choice: the tracked hand's orientation drives the wrist** (rather than leaving the
wrist straight). In-hand rotation of the pen leans on the wrist: replaying the DAPG pen
policy's measured joint trajectories open loop (benchmarks/pen_gait.py) turned the pen to
its goal in 20 of 40 episodes with the wrist and in 6 of 40 with it held straight. A hand
tracker sees the hand, not the forearm, so the hand's orientation relative to the robot's
rest pose is what the wrist is asked for; the hand's position is ignored (nothing can move
it).

Per frame, the palm fit's rotation R (robot rest palm → tracked palm, world) is written in
the frame B = [w0, w1, w0 × w1] of the wrist axes at rest (WRJ0's x, WRJ1's y, w0 × w1 along
the fingers): M = Bᵀ R B ≈ Ry(q1) Rx(q0). The two joints can point the fingers anywhere in
their ranges, not twist the hand about them (forearm pronation, which the mount lacks), so
they are solved to point the fingers' axis exactly where R points it —
q0 = asin(−M[1, 2]), q1 = atan2(M[0, 2], M[2, 2]) — the twist is dropped, and both are
clamped to the joint ranges. Forward kinematics (`transform_points`, for the synthetic
demonstrator) is the product of exponentials of the two rest axes.

The pose filter matters more here than on the arm: the arm's filter is strong because the
base pivots half a metre behind the palm, but the wrist pivots at the palm and the pen
needs its motion fast (a 1 Hz low-pass on the replayed wrist: 3 of 40). The retargeter
therefore filters a wrist-mounted hand's palm pose with `RetargetConfig.wrist_pose_filter`
(`pose_filter_setting`).

Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from backend.retarget.alignment import Alignment, BaseKinematics, BasePose, rotation_exp
from backend.sim import constants as C

#: The wrist joints in kinematic order (WRJ1 on the wrist body, WRJ0 on the palm).
WRIST_JOINTS = ("WRJ1", "WRJ0")


class WristMount:
    """Alignment and kinematics of a hand whose forearm is fixed (pen): the palm's
    orientation → the two wrist joint targets (see the module docstring)."""

    #: The RetargetConfig field holding this mount's palm-pose filter.
    pose_filter_setting = "wrist_pose_filter"

    def __init__(self, model: mujoco.MjModel) -> None:
        present = [n for n in C.BASE_JOINTS
                   if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) >= 0]
        if present:
            raise ValueError(f"the model has base joints {present}: an arm-mounted hand, "
                             "not a fixed wrist mount")
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in WRIST_JOINTS]
        if min(ids) < 0:
            raise ValueError(f"a fixed-mount hand needs the wrist joints {WRIST_JOINTS}")
        # The retargeter writes the mount's joints into the first actuators (pen: A_WRJ1,
        # A_WRJ0, then the 22 fingers).
        first = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])
                 for a in range(min(2, model.nu))]
        if tuple(first) != WRIST_JOINTS:
            raise ValueError(f"the first actuators must drive {WRIST_JOINTS}, got {first}")
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        self.axes = np.array([data.xaxis[j] for j in ids])  # (2, 3) world, rest: WRJ1, WRJ0
        self.anchors = np.array([data.xanchor[j] for j in ids])  # (2, 3) world, rest
        w1, w0 = self.axes
        if abs(float(w1 @ w0)) > 1e-6:
            raise ValueError("the wrist axes must be perpendicular")
        self.frame = np.column_stack([w0, w1, np.cross(w0, w1)])  # B of the module docstring
        self.lower = model.jnt_range[ids, 0].copy()
        self.upper = model.jnt_range[ids, 1].copy()
        self.present = np.ones(2, dtype=bool)
        self.complete = True

    @property
    def n_joints(self) -> int:
        """Joints (and actuators) the mount places the hand with: the two wrist joints."""
        return 2

    def actuated(self, q: np.ndarray) -> np.ndarray:
        """The mount's joint targets (WRJ1, WRJ0) in actuator order."""
        return q

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """Palm rotation (3, 3) relative to rest for wrist joints q (WRJ1, WRJ0)."""
        return rotation_exp(self.axes[0] * q[0]) @ rotation_exp(self.axes[1] * q[1])

    def inverse(self, rot: np.ndarray) -> np.ndarray:
        """Unclamped (WRJ1, WRJ0) pointing the fingers as `rot` (palm rest → now) does."""
        m = self.frame.T @ rot @ self.frame
        q0 = math.asin(min(max(-float(m[1, 2]), -1.0), 1.0))
        q1 = math.atan2(float(m[0, 2]), float(m[2, 2]))
        return np.array([q1, q0])

    def clamp(self, q: np.ndarray) -> BasePose:
        clamped = np.minimum(np.maximum(q, self.lower), self.upper)
        return BasePose(q=clamped, clamped=bool(np.any(clamped != q)), unclamped=q.copy())

    def align(self, rotation: np.ndarray, centroid: np.ndarray, robot_palm: np.ndarray, *,
              scale: float = 1.0, rms_m: float = 0.0, start: BasePose | None = None
              ) -> Alignment:
        """The wrist targets for a palm fit (rotation robot rest → world, centroid), clamped
        (closed form: `start`, the arm's warm start, is not needed)."""
        trans = centroid - rotation @ robot_palm.mean(axis=0)
        return Alignment(base=self.clamp(self.inverse(rotation)), rotation=rotation,
                         translation=trans, scale=scale, rms_m=rms_m)

    def transform_points(self, q: np.ndarray, ref_points: np.ndarray,
                         wrist: np.ndarray | None = None) -> np.ndarray:
        """Points of the hand at rest (world, (N, 3)) → where wrist joints q put them (the
        arm's interface: `wrist` is for an arm whose wrist joins its fit; here q is it)."""
        if wrist is not None and np.any(wrist):
            raise ValueError("a fixed wrist mount's joints are q; got extra wrist angles "
                             f"{np.asarray(wrist).tolist()}")
        (a1, a0), (w1, w0) = self.anchors, self.axes
        points = (ref_points - a0) @ rotation_exp(w0 * q[1]).T + a0  # the distal joint first
        return (points - a1) @ rotation_exp(w1 * q[0]).T + a1


def hand_mount(model: mujoco.MjModel) -> BaseKinematics | WristMount:
    """The arm (any of the six base joints present: `BaseKinematics`) or the fixed wrist
    mount (none: `WristMount`) that places this model's hand."""
    if any(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) >= 0 for n in C.BASE_JOINTS):
        return BaseKinematics(model)
    return WristMount(model)
