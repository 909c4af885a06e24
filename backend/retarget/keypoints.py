"""The keypoint frame: 21 hand landmarks in MediaPipe order, with validation.

A `KeypointFrame` is what every keypoint source produces and what the retargeter consumes:
21 landmarks (metres, in the tracker's frame), a timestamp (seconds), a confidence per landmark
and the handedness. `validate_frame` checks one frame on its own (shape, finite values,
plausible bone lengths); `TimeChecker` adds the check that needs history (strictly increasing
timestamps). Errors are `KeypointError` (a `ValueError`) naming the bad value, so a WebSocket
handler can send the message back to the tracker as is.

JSON form of one frame (one line of a `.jsonl` recording, one WebSocket message)::

    {"t": 0.016, "keypoints": [[x, y, z], ... 21 rows], "confidence": [c0, ..., c20],
     "handedness": "right"}

`confidence` (default all 1.0) and `handedness` (default "right") are optional.

Must not import MuJoCo, torch, FastAPI or the store (numpy and the settings base only; used
by the API layer too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from backend.core.settings_model import ConfigError, SettingsModel

NUM_LANDMARKS = 21

# MediaPipe Hands landmark indices.
WRIST = 0
THUMB_CMC, THUMB_MCP, THUMB_IP, THUMB_TIP = 1, 2, 3, 4
INDEX_MCP, INDEX_PIP, INDEX_DIP, INDEX_TIP = 5, 6, 7, 8
MIDDLE_MCP, MIDDLE_PIP, MIDDLE_DIP, MIDDLE_TIP = 9, 10, 11, 12
RING_MCP, RING_PIP, RING_DIP, RING_TIP = 13, 14, 15, 16
PINKY_MCP, PINKY_PIP, PINKY_DIP, PINKY_TIP = 17, 18, 19, 20

LANDMARK_NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)

# Landmark chains per finger, from the palm outwards (MediaPipe's own connection list).
FINGERS: dict[str, tuple[int, ...]] = {
    "thumb": (THUMB_CMC, THUMB_MCP, THUMB_IP, THUMB_TIP),
    "index": (INDEX_MCP, INDEX_PIP, INDEX_DIP, INDEX_TIP),
    "middle": (MIDDLE_MCP, MIDDLE_PIP, MIDDLE_DIP, MIDDLE_TIP),
    "ring": (RING_MCP, RING_PIP, RING_DIP, RING_TIP),
    "pinky": (PINKY_MCP, PINKY_PIP, PINKY_DIP, PINKY_TIP),
}

# The 20 bones (parent, child): wrist to each finger's first landmark, then along the finger.
BONES: tuple[tuple[int, int], ...] = tuple(
    [(WRIST, chain[0]) for chain in FINGERS.values()]
    + [(chain[i], chain[i + 1]) for chain in FINGERS.values() for i in range(len(chain) - 1)]
)

# The wrist + knuckle pattern used for the base alignment: the rigid part of the hand. The
# little finger's knuckle is left out: it moves with the metacarpal joint (LFJ4 on the Adroit,
# the 4th/5th carpometacarpal joints in a human hand) when the hand cups, which would tilt
# the fitted palm as the hand closes.
PALM_POINTS = (WRIST, THUMB_CMC, INDEX_MCP, MIDDLE_MCP, RING_MCP)

HANDEDNESS = ("right", "left")


class KeypointError(ValueError):
    """A keypoint frame (or recording) that cannot be retargeted; the message names the value."""


class BoneLimits(SettingsModel):
    """Plausible bone lengths of a human hand seen by a tracker, metres.

    Adult bones run from ~15 mm (distal phalanges) to ~100 mm (wrist to knuckles); the bounds
    leave room for children, large hands and tracker scale error but reject garbage (a 10 m
    bone, collapsed points).
    """

    min_m: float = Field(0.001, gt=0.0, le=0.1)
    """Shortest accepted bone (collapsed landmarks below this)."""
    max_m: float = Field(0.25, gt=0.0, le=10.0)
    """Longest accepted bone."""
    max_abs_coordinate_m: float = Field(100.0, gt=0.0, le=1e6)
    """Largest accepted |coordinate| (a tracker reporting kilometres is broken)."""

    @model_validator(mode="after")
    def _shortest_below_longest(self) -> BoneLimits:
        if self.min_m >= self.max_m:
            raise ConfigError(f"BoneLimits.min_m ({self.min_m}) must be below max_m "
                              f"({self.max_m})", "min_m")
        return self


DEFAULT_LIMITS = BoneLimits()


@dataclass
class KeypointFrame:
    """One tracker frame: 21 landmarks (metres, tracker frame), time, confidences, handedness."""

    keypoints: np.ndarray  # (21, 3) float64, metres
    t: float  # seconds, strictly increasing within a stream
    confidence: np.ndarray = field(default_factory=lambda: np.ones(NUM_LANDMARKS))  # (21,)
    handedness: str = "right"

    def to_json(self) -> dict[str, Any]:
        """The JSON-lines form (see the module docstring)."""
        return {"t": float(self.t),
                "keypoints": np.round(np.asarray(self.keypoints, dtype=float), 6).tolist(),
                "confidence": np.round(np.asarray(self.confidence, dtype=float), 4).tolist(),
                "handedness": self.handedness}

    @classmethod
    def from_json(cls, obj: Any, *, limits: BoneLimits = DEFAULT_LIMITS) -> KeypointFrame:
        """Parse and validate the JSON form; KeypointError names what is wrong."""
        if not isinstance(obj, dict):
            raise KeypointError(f"a keypoint frame must be a JSON object, got {type(obj).__name__}")
        unknown = set(obj) - {"t", "keypoints", "confidence", "handedness"}
        if unknown:
            raise KeypointError(
                f"unknown keypoint frame field(s) {sorted(unknown)}; "
                "expected t, keypoints, confidence, handedness")
        if "t" not in obj or "keypoints" not in obj:
            raise KeypointError("a keypoint frame needs 't' (seconds) and 'keypoints' (21×3)")
        try:
            t = float(obj["t"])
            keypoints = np.asarray(obj["keypoints"], dtype=np.float64)
            confidence = (np.ones(NUM_LANDMARKS) if obj.get("confidence") is None
                          else np.asarray(obj["confidence"], dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise KeypointError(f"keypoint frame has non-numeric values: {exc}") from exc
        frame = cls(keypoints=keypoints, t=t, confidence=confidence,
                    handedness=str(obj.get("handedness", "right")))
        validate_frame(frame, limits)
        return frame


_BONE_PARENTS = np.array([b[0] for b in BONES])
_BONE_CHILDREN = np.array([b[1] for b in BONES])


def bone_lengths(keypoints: np.ndarray) -> np.ndarray:
    """Lengths of the 20 `BONES`, metres. keypoints: (21, 3) or (T, 21, 3) → (20,) or (T, 20)."""
    kp = np.asarray(keypoints)
    diff = kp[..., _BONE_CHILDREN, :] - kp[..., _BONE_PARENTS, :]
    return np.sqrt(np.einsum("...i,...i->...", diff, diff))


def validate_frame(frame: KeypointFrame, limits: BoneLimits = DEFAULT_LIMITS) -> None:
    """Check one frame on its own; raise KeypointError naming the first bad value.

    Checks: keypoints shape (21, 3) and finite; |coordinates| bounded; every bone length within
    `limits`; timestamp finite; confidence shape (21,) within [0, 1]; handedness right/left.
    """
    kp = frame.keypoints
    if not isinstance(kp, np.ndarray) or kp.shape != (NUM_LANDMARKS, 3):
        shape = getattr(kp, "shape", type(kp).__name__)
        raise KeypointError(f"keypoints must have shape (21, 3), got {shape}")
    if not np.all(np.isfinite(kp)):
        bad = int(np.argwhere(~np.isfinite(kp))[0][0])
        raise KeypointError(
            f"keypoint {bad} ({LANDMARK_NAMES[bad]}) is not finite: {kp[bad].tolist()}")
    big = np.abs(kp).max()
    if big > limits.max_abs_coordinate_m:
        raise KeypointError(
            f"keypoint coordinate {big:.3g} m exceeds {limits.max_abs_coordinate_m} m "
            "(keypoints must be in metres)")
    lengths = bone_lengths(kp)
    for i in np.flatnonzero((lengths < limits.min_m) | (lengths > limits.max_m)):
        a, b = BONES[i]
        raise KeypointError(
            f"bone {LANDMARK_NAMES[a]}→{LANDMARK_NAMES[b]} is {lengths[i]:.4g} m long; "
            f"plausible bones are {limits.min_m}–{limits.max_m} m (keypoints must be in metres)")
    if not isinstance(frame.t, float | int) or not math.isfinite(frame.t):
        raise KeypointError(f"timestamp t must be a finite number of seconds, got {frame.t!r}")
    conf = frame.confidence
    if not isinstance(conf, np.ndarray) or conf.shape != (NUM_LANDMARKS,):
        raise KeypointError(
            f"confidence must have shape (21,), got {getattr(conf, 'shape', type(conf).__name__)}")
    if not np.all(np.isfinite(conf)) or conf.min() < 0.0 or conf.max() > 1.0:
        raise KeypointError(f"confidence values must be in [0, 1], got {conf.tolist()}")
    if frame.handedness not in HANDEDNESS:
        raise KeypointError(f"handedness must be 'right' or 'left', got {frame.handedness!r}")


class TimeChecker:
    """The history part of validation: timestamps must strictly increase within a stream.

    `check(t)` raises without changing state; `accept(t)` records a frame that was used, so a
    rejected frame never moves the clock.
    """

    def __init__(self) -> None:
        self.last_t: float | None = None

    def check(self, t: float) -> None:
        if self.last_t is not None and not t > self.last_t:
            raise KeypointError(
                f"timestamp went backwards or repeated: t={t!r} s after t={self.last_t!r} s "
                "(frame timestamps must strictly increase)")

    def accept(self, t: float) -> None:
        self.last_t = float(t)

    def reset(self) -> None:
        self.last_t = None


def mirror_to_right(keypoints: np.ndarray) -> np.ndarray:
    """A left hand as the right hand the Adroit model is: mirror the tracker x axis."""
    out = np.array(keypoints, dtype=np.float64, copy=True)
    out[..., 0] *= -1.0
    return out
