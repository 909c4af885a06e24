"""Per-demonstrator hand calibration: how to size a human hand to the Adroit hand.

A short capture of the demonstrator's hand held open and still (any pose works, since bone
lengths do not depend on the pose; an open hand keeps every landmark visible) gives:

* `scale`: robot palm size / human palm size, applied to the whole hand about the wrist. Palm
  size = mean of the four wrist→knuckle distances and the index↔little knuckle span, the
  parts of the hand a tracker sees most reliably;
* `finger_scale`: per finger, robot finger length / scaled human finger length, applied
  along the finger from its first landmark, so long or short fingers still reach the robot's
  fingertip targets.

Medians over the capture's frames make it robust to tracking outliers. The result is a plain
dict (`to_dict` / `from_dict`) that the CLI and the studio store per demonstrator.

Must not import MuJoCo, torch, FastAPI or the store.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.retarget import keypoints as K

CALIBRATION_VERSION = 1
_KNUCKLES = (K.INDEX_MCP, K.MIDDLE_MCP, K.RING_MCP, K.PINKY_MCP)


def palm_size(keypoints: np.ndarray) -> np.ndarray:
    """Palm size of (21, 3) or (T, 21, 3) keypoints → scalar or (T,), metres."""
    kp = np.asarray(keypoints)
    reach = np.linalg.norm(kp[..., list(_KNUCKLES), :] - kp[..., K.WRIST:K.WRIST + 1, :], axis=-1)
    span = np.linalg.norm(kp[..., K.INDEX_MCP, :] - kp[..., K.PINKY_MCP, :], axis=-1)
    return (reach.sum(axis=-1) + span) / 5.0


def finger_lengths(keypoints: np.ndarray) -> dict[str, np.ndarray]:
    """Per finger, the summed bone lengths of its chain; scalar or (T,) per finger."""
    kp = np.asarray(keypoints)
    out = {}
    for finger, chain in K.FINGERS.items():
        segments = kp[..., list(chain[1:]), :] - kp[..., list(chain[:-1]), :]
        out[finger] = np.linalg.norm(segments, axis=-1).sum(axis=-1)
    return out


@dataclass
class HandCalibration:
    """How to size one demonstrator's hand to the robot's (see the module docstring)."""

    scale: float = 1.0
    """Robot / human palm size, applied about the wrist."""
    finger_scale: dict[str, float] = field(default_factory=lambda: dict.fromkeys(K.FINGERS, 1.0))
    """Per finger, robot length / scaled human length, applied from the finger's base."""
    human_palm_m: float | None = None
    """The demonstrator's palm size as captured, metres (None: uncalibrated default)."""
    frames: int = 0
    """Frames of the neutral-pose capture used."""

    def __post_init__(self) -> None:
        if not 0.2 <= self.scale <= 5.0:
            raise ValueError(f"calibration scale {self.scale} is implausible (expected 0.2–5)")
        unknown = set(self.finger_scale) - set(K.FINGERS)
        if unknown:
            raise ValueError(f"unknown finger(s) in finger_scale: {sorted(unknown)}")
        for finger, value in self.finger_scale.items():
            if not 0.5 <= value <= 2.0:
                raise ValueError(f"finger_scale[{finger!r}] = {value} is implausible (0.5–2)")
        self.finger_scale = {f: float(self.finger_scale.get(f, 1.0)) for f in K.FINGERS}
        self._factors_for: tuple[float, ...] | None = None

    def _factors(self) -> tuple[np.ndarray, np.ndarray]:
        """Per landmark: the finger base it scales from and by how much (for `apply`)."""
        key = tuple(self.finger_scale[f] for f in K.FINGERS)
        if key != self._factors_for:
            self._base = np.arange(K.NUM_LANDMARKS)
            self._factor = np.ones(K.NUM_LANDMARKS)
            for finger, chain in K.FINGERS.items():
                self._base[list(chain[1:])] = chain[0]
                self._factor[list(chain[1:])] = self.finger_scale[finger]
            self._factors_for = key
        return self._base, self._factor

    def apply(self, keypoints: np.ndarray) -> np.ndarray:
        """Human keypoints (21, 3) → robot-sized keypoints (21, 3), same frame and wrist."""
        wrist = keypoints[K.WRIST]
        out = wrist + self.scale * (keypoints - wrist)
        # Finger bases are never scaled themselves, so one vectorised pass is exact.
        index, factor = self._factors()
        base = out[index]
        return base + factor[:, None] * (out - base)

    def to_dict(self) -> dict[str, Any]:
        return {"version": CALIBRATION_VERSION, "scale": self.scale,
                "finger_scale": dict(self.finger_scale), "human_palm_m": self.human_palm_m,
                "frames": self.frames}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> HandCalibration:
        version = values.get("version", CALIBRATION_VERSION)
        if version != CALIBRATION_VERSION:
            raise ValueError(f"unsupported calibration version {version!r}")
        return cls(scale=float(values["scale"]),
                   finger_scale={k: float(v) for k, v in values.get("finger_scale", {}).items()},
                   human_palm_m=values.get("human_palm_m"), frames=int(values.get("frames", 0)))


def calibrate(capture: np.ndarray, robot_rest: np.ndarray) -> HandCalibration:
    """Calibration from a neutral-pose capture.

    capture: (T, 21, 3) human keypoints (T ≥ 1, metres, already validated);
    robot_rest: (21, 3) the robot hand's landmarks (`HandKinematics.rest`).
    """
    capture = np.asarray(capture, dtype=np.float64)
    if capture.ndim == 2:
        capture = capture[None]
    if capture.ndim != 3 or capture.shape[1:] != (K.NUM_LANDMARKS, 3) or capture.shape[0] < 1:
        raise K.KeypointError(f"calibration capture must have shape (T, 21, 3), got {capture.shape}")
    human_palm = float(np.median(palm_size(capture)))
    if human_palm < 0.02:
        raise K.KeypointError(f"captured palm size {human_palm:.4f} m is too small to calibrate")
    scale = float(palm_size(robot_rest)) / human_palm
    robot_fingers = finger_lengths(robot_rest)
    human_fingers = finger_lengths(capture)
    finger_scale = {f: float(robot_fingers[f] / (scale * np.median(human_fingers[f])))
                    for f in K.FINGERS}
    return HandCalibration(scale=scale, finger_scale=finger_scale, human_palm_m=human_palm,
                           frames=int(capture.shape[0]))
