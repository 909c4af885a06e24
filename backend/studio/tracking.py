"""Tracked input in a studio session: the newest keypoint frame waiting for the control loop,
event rates, how well the hand is tracked (none / lost / low confidence / ok), the tracked
hand's ghost in the scene, and calibration from the frames of the last seconds.

`SessionTracking` is a part of `StudioSession` (a base class) kept in a module of its own: it
works on the session's state under the session's lock. Must not import FastAPI.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.retarget import keypoints as K
from backend.studio.settings import SessionError, SessionSettings

log = logging.getLogger(__name__)


@dataclass
class PendingFrame:
    frame: K.KeypointFrame
    seq: int | None
    received: float  # perf_counter when the socket got it


class RateMeter:
    """Events per second over a sliding window."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._times: list[float] = []

    def tick(self, now: float) -> None:
        self._times.append(now)
        cutoff = now - self.window_s
        while self._times and self._times[0] < cutoff:
            self._times.pop(0)

    def rate(self, now: float) -> float:
        cutoff = now - self.window_s
        recent = [t for t in self._times if t >= cutoff]
        return len(recent) / self.window_s

    def rate_now(self) -> float:
        return self.rate(time.perf_counter())


class RealTimeMonitor:
    """Whether the control loop keeps the MDP's real time. The studio steps the simulation
    once a tick; a tick that takes longer than its period (PSO, other sessions, training on
    the same cores) slows the robot hand down against the demonstrator's own: slow motion.
    `behind` once the measured rate has stayed under `threshold` of the target for `hold_s`
    (one slow tick, a garbage-collector pause, is not slow motion); readings in the first
    `warmup_s` of a loop, while its rate meter fills, do not count."""

    def __init__(self, threshold: float = 0.95, hold_s: float = 1.0,
                 warmup_s: float = 1.5) -> None:
        self.threshold, self.hold_s, self.warmup_s = threshold, hold_s, warmup_s
        self._started: float | None = None
        self._below_since: float | None = None

    def restart(self, now: float) -> None:
        """The loop (re)started at `now`: the rate meter is empty again."""
        self._started, self._below_since = now, None

    def update(self, measured_hz: float, target_hz: float, now: float, *,
               stepping: bool = True) -> dict[str, Any]:
        """The status's `real_time`: factor (measured / target), behind, and for how long."""
        factor = measured_hz / target_hz if target_hz > 0 else None
        warm = self._started is not None and now - self._started >= self.warmup_s
        if not stepping or not warm or factor is None or factor >= self.threshold:
            self._below_since = None
        elif self._below_since is None:
            self._below_since = now
        behind_s = 0.0 if self._below_since is None else now - self._below_since
        return {"factor": None if factor is None else round(factor, 3),
                "target_hz": target_hz, "behind": behind_s >= self.hold_s and behind_s > 0,
                "behind_s": round(behind_s, 2)}


#: Tracked frames kept for a calibration capture (a few seconds at a tracker's rate).
CALIBRATION_BUFFER = 600
#: A calibration capture must be this still: median over landmarks of the norm of their
#: position std over the frames, metres.
CALIBRATION_STILL_M = 0.025  # tracking noise (~10 mm here) passes, a moving hand does not
#: A tracked hand whose last frame is older than this is "lost" (its ghost is hidden).
TRACKING_LOST_S = 0.5
#: Mean landmark confidence under which tracking is reported as low.
LOW_CONFIDENCE = 0.5



class SessionTracking:
    """Tracking quality and calibration of a `StudioSession` (see the module docstring)."""

    # The session's state these methods use (set by StudioSession.__init__ / _build).
    _lock: threading.RLock
    _recent_frames: collections.deque
    id: str
    settings: SessionSettings
    store: Any
    recorder: Any
    retargeter: Any
    last_frame_at: float | None
    ghost_confidence: float

    def _ghost(self, frame: K.KeypointFrame) -> np.ndarray | None:
        assert self.retargeter is not None
        kp = frame.keypoints
        if frame.handedness == "left":
            kp = K.mirror_to_right(kp)
        return self.retargeter.workspace.to_world(self.retargeter.calibration.apply(kp))

    def calibrate(self, seconds: float = 2.0) -> dict[str, Any]:
        """Measure the demonstrator's hand from the tracked frames of the last `seconds` of
        tracker time (the open hand held still), store the calibration for them and use it
        from the next frame on. Refused (SessionError, nothing stored) while the hand is not
        tracked, with too few frames or with a moving hand."""
        from backend.retarget.calibration import calibrate

        with self._lock:
            if self.retargeter is None or self.settings.input_source == "teleop":
                raise SessionError("calibration needs a tracked hand (webcam or keypoint "
                                   "stream input), not teleoperation")
            if self.recorder.state == "recording":
                raise SessionError("stop the recording before calibrating")
            recent = list(self._recent_frames) if self.tracking() in ("ok", "low_confidence") \
                else []
            since = recent[-1][0] - seconds if recent else 0.0
            capture = [kp for t, kp in recent if t >= since]
            if len(capture) < 10:
                raise SessionError(f"only {len(capture)} tracked frame(s) in the last "
                                   f"{seconds:g} s: hold your open hand in view, then calibrate")
            frames = np.asarray(capture)
            spread = float(np.median(np.linalg.norm(frames.std(axis=0), axis=1)))
            if spread > CALIBRATION_STILL_M:
                raise SessionError(f"the hand moved during the capture ({spread * 1e3:.0f} mm "
                                   f"landmark spread, at most {CALIBRATION_STILL_M * 1e3:.0f} "
                                   "mm): hold it open and still, then calibrate again")
            try:
                calibration = calibrate(frames, self.retargeter.hand.rest)
            except (K.KeypointError, ValueError) as exc:
                raise SessionError(f"calibration failed: {exc}") from exc
            if self.store is not None:
                self.store.demonstrators.set_calibration(self.settings.demonstrator,
                                                         calibration.to_dict())
            self.retargeter.calibration = calibration
            log.info("session %s calibrated %r from %d frames: scale %.3f", self.id,
                     self.settings.demonstrator, len(capture), calibration.scale)
            return {"demonstrator": self.settings.demonstrator, "spread_mm": round(spread * 1e3, 2),
                    "stored": self.store is not None, **calibration.to_dict()}

    def tracking(self, now: float | None = None) -> str:
        """`none` (no tracker frame yet), `lost` (none for TRACKING_LOST_S), `low_confidence`,
        `ok`, or `teleop`."""
        if self.settings.input_source == "teleop":
            return "teleop"
        if self.last_frame_at is None:
            return "none"
        now = time.perf_counter() if now is None else now
        if now - self.last_frame_at > TRACKING_LOST_S:
            return "lost"
        return "low_confidence" if self.ghost_confidence < LOW_CONFIDENCE else "ok"
