"""Teleoperation without a camera: the wrist gizmo's pose and the grasp slider become the
keypoints a tracker would see of the robot's own hand (`TeleopHand`), so teleoperated demos go
through the same retargeter, control compensation and PSO as tracked ones. Must not import
FastAPI.
"""

from __future__ import annotations

import numpy as np

from backend.retarget import keypoints as K
from backend.retarget.retargeter import OnlineRetargeter

# Finger joints (rad) of the teleop hand fully closed: a loose power grasp around a ball, the
# DIP joints following the PIP ones as the Adroit coupling tendons make them.
TELEOP_GRASP: dict[str, float] = {
    **{f"{f}J2": 1.1 for f in ("FF", "MF", "RF", "LF")},
    **{f"{f}J1": 1.2 for f in ("FF", "MF", "RF", "LF")},
    **{f"{f}J0": 1.2 * 1.142 for f in ("FF", "MF", "RF", "LF")},
    "LFJ4": 0.4, "THJ4": 0.9, "THJ3": 1.1, "THJ2": 0.2, "THJ1": 0.4, "THJ0": -0.5,
}


class TeleopHand:
    """Wrist pose + grasp amount → keypoints of the robot's own hand in the tracker frame.

    The wrist gizmo gives the wrist landmark's world pose; the grasp amount (0 open, 1 closed)
    blends the finger joints towards a power-grasp posture; forward kinematics of the robot
    hand gives the 21 landmarks, and the workspace mapping's inverse puts them into the
    tracker frame, where the retargeter expects them (its calibration is the identity for
    teleop sessions: the hand already has the robot's size).
    """

    def __init__(self, retargeter: OnlineRetargeter) -> None:
        from backend.retarget.ik import FINGER_JOINTS

        self.hand = retargeter.hand
        self.workspace = retargeter.workspace
        self.rest = self.hand.rest
        self.wrist_rest = self.rest[K.WRIST].copy()
        closed = np.array([TELEOP_GRASP.get(name, 0.0) for name in FINGER_JOINTS])
        opened = 0.1 * closed
        opened[FINGER_JOINTS.index("THJ4")] = 0.5  # thumb a little opposed, as a relaxed hand
        self.open = np.clip(opened, self.hand.lower, self.hand.upper)
        self.closed = np.clip(closed, self.hand.lower, self.hand.upper)
        self.position = self.wrist_rest.copy()
        self.rotation = np.eye(3)
        self.grasp = 0.0

    def keypoints(self) -> np.ndarray:
        """The current teleop hand as tracker-frame keypoints (21, 3)."""
        q = (1.0 - self.grasp) * self.open + self.grasp * self.closed
        ref = self.hand.landmarks(q)
        world = self.position + (ref - self.wrist_rest) @ self.rotation.T
        return self.workspace.to_tracker(world)


def quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / max(np.linalg.norm(wxyz), 1e-12)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
