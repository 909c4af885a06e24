"""Where keypoint frames come from: one `KeypointSource` interface, several real sources.

* `StreamSource` — a live stream: the studio's WebSocket handler (or any tracker client)
  `push`es parsed JSON messages or frames in from its thread; the retargeter's control loop
  `poll`s the newest one each tick (older ones are dropped: a live retargeter wants the
  present, not a backlog). Bounded, thread-safe.
* `RecordingSource` — a recording file: JSON lines (one frame per line, the schema in
  `keypoints`) or NPZ (`keypoints` (T, 21, 3), optional `timestamps` (T,), `confidence`
  (T, 21), `handedness` (str)); NPZ without timestamps is taken at `rate_hz`. Either may
  carry the scene it was recorded in (the task's init_state_dict): a JSON-lines file as an
  optional first line `{"init_state": {"qpos": [...], ...}}`, an NPZ as arrays named
  `init_state/<key>`.
* `TeleopSource` — on-screen teleoperation: a wrist pose and a grasp closure in [0, 1] set by
  the studio's controls, synthesised into the keypoints a tracker would see of the Adroit
  hand in that pose, so teleoperation goes through the same retargeting path.
* `ListSource` — frames already in memory (tests, the synthetic demonstrator).

Every source returns validated `KeypointFrame`s or None when no new frame is available;
a recording also reports when it is exhausted. Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import json
import logging
import threading
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from backend.retarget import keypoints as K
from backend.retarget.alignment import BaseKinematics, WorkspaceMapping, rot_xyz
from backend.retarget.ik import HandKinematics
from backend.retarget.synthetic import TOUCH_POSTURE, open_posture
from backend.sim.tasks import Task

log = logging.getLogger(__name__)


class KeypointSource(ABC):
    """A supply of keypoint frames for one session."""

    @abstractmethod
    def poll(self) -> K.KeypointFrame | None:
        """The next frame to retarget, or None if none is available right now."""

    @property
    def exhausted(self) -> bool:
        """True when no frame will ever come again (a finished recording)."""
        return False

    def close(self) -> None:  # noqa: B027 - sources without resources keep this no-op
        """Release resources; polling afterwards returns None."""

    def __iter__(self) -> Iterator[K.KeypointFrame]:
        """All frames until exhausted (for offline sources)."""
        while not self.exhausted:
            frame = self.poll()
            if frame is None:
                if self.exhausted:
                    break
                raise RuntimeError(f"{type(self).__name__} has no frame now; iterate only "
                                   "offline sources")
            yield frame


class ListSource(KeypointSource):
    """Frames held in memory, in order."""

    def __init__(self, frames: Iterable[K.KeypointFrame]) -> None:
        self._frames = deque(frames)

    def poll(self) -> K.KeypointFrame | None:
        return self._frames.popleft() if self._frames else None

    @property
    def exhausted(self) -> bool:
        return not self._frames


class StreamSource(KeypointSource):
    """A live stream fed from another thread (the studio's WebSocket handler).

    `push` accepts a `KeypointFrame` or its JSON form (a dict or a JSON string) and raises
    KeypointError for a malformed one, so the handler can answer the tracker; `poll` returns
    the newest frame since the last poll. At most `maxlen` frames are buffered.
    """

    def __init__(self, *, maxlen: int = 64, limits: K.BoneLimits = K.DEFAULT_LIMITS) -> None:
        self._queue: deque[K.KeypointFrame] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._limits = limits
        self._closed = False
        self.received = 0
        self.dropped = 0

    def push(self, message: K.KeypointFrame | dict[str, Any] | str | bytes) -> K.KeypointFrame:
        if isinstance(message, str | bytes):
            try:
                message = json.loads(message)
            except json.JSONDecodeError as exc:
                raise K.KeypointError(f"keypoint message is not valid JSON: {exc}") from exc
        frame = (message if isinstance(message, K.KeypointFrame)
                 else K.KeypointFrame.from_json(message, limits=self._limits))
        if isinstance(message, K.KeypointFrame):
            K.validate_frame(frame, self._limits)
        with self._lock:
            if self._closed:
                raise K.KeypointError("the keypoint stream is closed")
            self._queue.append(frame)
            self.received += 1
        return frame

    def poll(self) -> K.KeypointFrame | None:
        with self._lock:
            if not self._queue:
                return None
            newest = self._queue.pop()
            self.dropped += len(self._queue)
            self._queue.clear()
            return newest

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._queue.clear()

    @property
    def exhausted(self) -> bool:
        with self._lock:
            return self._closed and not self._queue


def read_jsonl(path: str | Path, *, limits: K.BoneLimits = K.DEFAULT_LIMITS
               ) -> tuple[list[K.KeypointFrame], dict[str, np.ndarray] | None]:
    """(frames, init_state or None) of a JSON-lines recording; KeypointError names the bad
    line."""
    frames: list[K.KeypointFrame] = []
    init_state = None
    with open(path, encoding="utf-8") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if not frames and init_state is None and isinstance(obj, dict) and set(obj) == {
                        "init_state"}:
                    init_state = {k: np.asarray(v, dtype=np.float64)
                                  for k, v in dict(obj["init_state"]).items()}
                    continue
                frames.append(K.KeypointFrame.from_json(obj, limits=limits))
            except json.JSONDecodeError as exc:
                raise K.KeypointError(f"{path}:{number}: not valid JSON: {exc}") from exc
            except (K.KeypointError, TypeError, ValueError) as exc:
                raise K.KeypointError(f"{path}:{number}: {exc}") from exc
    return frames, init_state


def write_jsonl(path: str | Path, frames: Iterable[K.KeypointFrame],
                init_state: dict[str, np.ndarray] | None = None) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        if init_state is not None:
            fh.write(json.dumps({"init_state": {k: np.asarray(v).tolist()
                                                for k, v in init_state.items()}}) + "\n")
        for frame in frames:
            fh.write(json.dumps(frame.to_json()) + "\n")


def read_npz(path: str | Path, *, rate_hz: float = 100.0,
             limits: K.BoneLimits = K.DEFAULT_LIMITS
             ) -> tuple[list[K.KeypointFrame], dict[str, np.ndarray] | None]:
    """(frames, init_state or None) of an NPZ recording (arrays: see the module docstring)."""
    with np.load(path, allow_pickle=False) as data:
        init_state = {key.split("/", 1)[1]: np.asarray(data[key], dtype=np.float64)
                      for key in data.files if key.startswith("init_state/")} or None
        if "keypoints" not in data:
            raise K.KeypointError(f"{path}: NPZ recording has no 'keypoints' array "
                                  f"(found {sorted(data.files)})")
        keypoints = np.asarray(data["keypoints"], dtype=np.float64)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (K.NUM_LANDMARKS, 3):
            raise K.KeypointError(f"{path}: keypoints must have shape (T, 21, 3), "
                                  f"got {keypoints.shape}")
        count = keypoints.shape[0]
        times = (np.asarray(data["timestamps"], dtype=np.float64) if "timestamps" in data
                 else np.arange(count) / rate_hz)
        if times.shape != (count,):
            raise K.KeypointError(f"{path}: timestamps must have shape ({count},), "
                                  f"got {times.shape}")
        confidence = (np.asarray(data["confidence"], dtype=np.float64) if "confidence" in data
                      else np.ones((count, K.NUM_LANDMARKS)))
        if confidence.shape != (count, K.NUM_LANDMARKS):
            raise K.KeypointError(f"{path}: confidence must have shape ({count}, 21), "
                                  f"got {confidence.shape}")
        handedness = str(data["handedness"]) if "handedness" in data else "right"
    frames = []
    checker = K.TimeChecker()
    for i in range(count):
        frame = K.KeypointFrame(keypoints=keypoints[i], t=float(times[i]),
                                confidence=confidence[i], handedness=handedness)
        try:
            K.validate_frame(frame, limits)
            checker.check(frame.t)
        except K.KeypointError as exc:
            raise K.KeypointError(f"{path}: frame {i}: {exc}") from exc
        checker.accept(frame.t)
        frames.append(frame)
    return frames, init_state


def write_npz(path: str | Path, frames: Sequence[K.KeypointFrame],
              init_state: dict[str, np.ndarray] | None = None) -> None:
    extra = {f"init_state/{k}": np.asarray(v) for k, v in (init_state or {}).items()}
    np.savez_compressed(path, keypoints=np.stack([f.keypoints for f in frames]),
                        timestamps=np.array([f.t for f in frames]),
                        confidence=np.stack([f.confidence for f in frames]),
                        handedness=frames[0].handedness if frames else "right", **extra)


class RecordingSource(ListSource):
    """A recording file (`.jsonl`/`.json` lines or `.npz`), read and validated up front."""

    def __init__(self, path: str | Path, *, rate_hz: float = 100.0,
                 limits: K.BoneLimits = K.DEFAULT_LIMITS) -> None:
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix in (".jsonl", ".json", ".ndjson"):
            frames, init_state = read_jsonl(path, limits=limits)
        elif suffix == ".npz":
            frames, init_state = read_npz(path, rate_hz=rate_hz, limits=limits)
        else:
            raise K.KeypointError(
                f"unknown recording format {suffix!r} ({path}); expected .jsonl or .npz")
        if not frames:
            raise K.KeypointError(f"{path}: the recording has no frames")
        self.path = path
        self.frames = frames
        self.init_state = init_state  # the scene it was recorded in, if the file says
        super().__init__(frames)


class TeleopSource(KeypointSource):
    """Teleoperation: a wrist pose and a grasp closure turned into tracker keypoints.

    `set_pose(position, rotation_xyz, closure)` comes from the studio's gizmo and slider:
    `position` is where the hand's wrist landmark should be on the table (world, metres),
    `rotation_xyz` the base rotation (ARRx, ARRy, ARRz, radians), `closure` in [0, 1] blends
    the open hand into a power grasp. Each `poll` yields the keypoints of the Adroit hand in
    that pose, in the tracker frame of `workspace`, timestamped by `clock` (seconds).
    """

    def __init__(self, task: Task, *, workspace: WorkspaceMapping | None = None,
                 open_fingers: np.ndarray | None = None,
                 closed_fingers: np.ndarray | None = None, clock: Any = None) -> None:
        self.hand = HandKinematics(task)
        self.base = BaseKinematics(task.model)
        self.workspace = workspace or WorkspaceMapping()
        self.open = open_posture() if open_fingers is None else np.asarray(open_fingers)
        self.closed = TOUCH_POSTURE.copy() if closed_fingers is None else np.asarray(closed_fingers)
        self._clock = clock
        self._t = 0.0
        self._lock = threading.Lock()
        self._base_q = np.zeros(6)
        self._closure = 0.0
        self._closed = False

    def set_pose(self, position: Sequence[float], rotation_xyz: Sequence[float] = (0, 0, 0),
                 closure: float = 0.0) -> None:
        position = np.asarray(position, dtype=np.float64)
        rotation = np.asarray(rotation_xyz, dtype=np.float64)
        if position.shape != (3,) or rotation.shape != (3,) or not (
                np.all(np.isfinite(position)) and np.all(np.isfinite(rotation))):
            raise ValueError(f"teleop pose needs finite 3-vectors, got {position}, {rotation}")
        if not 0.0 <= closure <= 1.0:
            raise ValueError(f"teleop closure must be in [0, 1], got {closure}")
        # The wrist landmark's world position fixes the slides once the rotation is chosen.
        wrist_ref = self.hand.rest[K.WRIST]
        local = self.base.R0.T @ (wrist_ref - self.base.p0)
        slides = self.base.R0.T @ (position - self.base.p0) - rot_xyz(rotation) @ local
        with self._lock:
            self._base_q = np.concatenate([slides, rotation])
            self._closure = float(closure)

    def poll(self) -> K.KeypointFrame | None:
        with self._lock:
            if self._closed:
                return None
            base_q, closure = self._base_q.copy(), self._closure
            self._t = float(self._clock()) if self._clock is not None else self._t + 0.01
            t = self._t
        fingers = self.open + closure * (self.closed - self.open)
        world = self.base.transform_points(base_q, self.hand.landmarks(fingers))
        return K.KeypointFrame(keypoints=self.workspace.to_tracker(world), t=t)

    def close(self) -> None:
        with self._lock:
            self._closed = True

    @property
    def exhausted(self) -> bool:
        return self._closed
