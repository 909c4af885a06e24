"""One demonstrator's studio session: simulation, retargeter, recorder, fixed-rate control loop.

Each session owns a private `Simulation` of its task, an `OnlineRetargeter` (keypoints →
actions, with PSO when enabled, position or velocity control), a `Recorder` and a thread that
runs the control loop at a fixed rate (100 Hz by default, the MDP's real time: frame_skip 5 ×
2 ms). Inputs never step the simulation themselves; they leave their newest frame here and
the loop consumes it on the next tick (zero-order hold in between, as the offline retargeter
does). Frames arriving faster than the control rate are superseded (counted, not queued), so
a fast tracker cannot build up lag.

Input sources: `webcam` and `stream` send keypoint frames over the session's WebSocket;
`teleop` turns the wrist gizmo's pose and the grasp slider into keypoints of the robot's own
hand (`TeleopHand`), which go through the same retargeter, so teleoperated demos get the same
control compensation and PSO as tracked ones.

Its other parts live beside it, each a base class working on the session's state under its
lock: modes.py (`playback` of a stored demo, `watch` of a trained policy), recording.py
(record / stop / discard / save), tracking.py (tracking quality, the ghost, calibration) and
viewers.py (one `StudioScene` and GUI per viser client, scene pushes).

Must not import FastAPI. Thread safety: `_lock` (re-entrant) guards the simulation, the
retargeter and mode changes; the control thread holds it for one tick at a time.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from backend.retarget import keypoints as K
from backend.retarget.alignment import WorkspaceMapping
from backend.retarget.calibration import HandCalibration
from backend.retarget.control import ControlMode, make_control
from backend.retarget.ik import LANDMARK_FRAMES, TIP_LANDMARKS
from backend.retarget.retargeter import OnlineRetargeter, StepTimings
from backend.sim import tasks as task_registry
from backend.sim.env import Simulation
from backend.sim.rollout import initial_state
from backend.studio.modes import SessionModes
from backend.studio.recorder import Recorder
from backend.studio.recording import SessionRecording
from backend.studio.settings import (
    Listener,
    SessionError,
    SessionSettings,
    SettingsError,
)
from backend.studio.teleop import TeleopHand, quat_to_matrix
from backend.studio.tracking import (
    CALIBRATION_BUFFER,
    PendingFrame,
    RateMeter,
    RealTimeMonitor,
    SessionTracking,
)
from backend.studio.viewers import SessionViewers, Viewer

log = logging.getLogger(__name__)

class StudioSession(SessionModes, SessionRecording, SessionTracking, SessionViewers):
    """See the module docstring."""

    def __init__(self, session_id: str, settings: SessionSettings, *, store: Any = None,
                 owner: str = "local") -> None:
        self.id = session_id
        self.owner = owner  # the principal that created it; only it (or an admin) may use it
        self.settings = settings
        self.store = store
        self.created = time.time()
        self._lock = threading.RLock()
        self._frame_lock = threading.Lock()
        self._pending: PendingFrame | None = None
        self._listeners: list[Listener] = []
        self._viewers: dict[int, Viewer] = {}
        self._sockets = 0
        self.idle_since: float | None = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.mode = "live"
        self.playback: Any = None  # backend.studio.playback.DemoPlayback
        self.watch: Any = None  # backend.studio.playback.PolicyWatch
        self.reward_field: tuple[np.ndarray, np.ndarray] | None = None
        self.last_error: str | None = None
        self.keypoint_bucket: Any = None  # the keypoint socket's per-session rate limiter
        #: called after close with (session id, viewer client ids); the server disconnects them
        self.on_close: Callable[[str, list[int]], None] | None = None
        # statistics
        self.control_rate = RateMeter()
        self.real_time = RealTimeMonitor()
        self.frame_rate = RateMeter()
        self.frames_accepted = 0
        self.frames_superseded = 0
        self.frames_rejected = 0
        self.last_timings = StepTimings()
        self._last_push = 0.0
        self._last_status_push = 0.0
        self._build()

    # ------------------------------------------------------------ construction
    def _calibration(self) -> HandCalibration:
        if self.settings.input_source == "teleop" or self.store is None:
            return HandCalibration()
        try:
            values = self.store.demonstrators.get_calibration(self.settings.demonstrator)
            return HandCalibration.from_dict(values) if values else HandCalibration()
        except Exception as exc:  # a broken store/calibration must not stop a demonstrator
            log.warning("could not use the calibration of %r (uncalibrated instead): %s",
                        self.settings.demonstrator, exc)
            return HandCalibration()

    def _build(self) -> None:
        """(Re)build task, simulation, retargeter, recorder from the settings; reset."""
        s = self.settings
        old = getattr(self, "retargeter", None)
        self.task = task_registry.load(s.task, control=s.control_mode)
        self.sim = Simulation(self.task)
        self.retargeter: OnlineRetargeter | None = None
        self.live_error: str | None = None
        try:
            self.retargeter = OnlineRetargeter(self.task, self.sim, config=s.retarget_config(),
                                               calibration=self._calibration(),
                                               workspace=WorkspaceMapping(), realtime=True)
        except (ValueError, TypeError, KeyError, RuntimeError) as exc:
            # The retargeter may not know every task's hand mounting; the scene, playback
            # and watching a run still work, live input is refused with this reason.
            self.live_error = (f"live retargeting is not available for {s.task}: "
                               f"{type(exc).__name__}: {exc}")
            log.warning("session %s: %s", self.id, self.live_error)
        if old is not None:
            old.close()
        self.control = self.retargeter.control if self.retargeter is not None else None
        self._hold_control: ControlMode | None = None  # velocity hold without a retargeter
        self.teleop = TeleopHand(self.retargeter) if self.retargeter is not None else None
        self._teleop_dirty = False
        self._teleop_frame: np.ndarray | None = None
        self._teleop_t = 0.0
        max_steps = s.max_record_steps or self.task.config.horizon
        self.recorder = Recorder(max_steps=max_steps)
        actuated = self.sim.model.actuator_trnid[:, 0]
        self._actuated_qpos = self.sim.model.jnt_qposadr[actuated].copy()
        self.reset(s.seed)

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"studio-{self.id[:6]}",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the loop and release resources; an unsaved episode is dropped."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        with self._lock:
            dropped = self.recorder.discard()
            if dropped:
                log.info("session %s closed with an unsaved episode of %d steps (dropped)",
                         self.id, dropped)
            if self.retargeter is not None:
                self.retargeter.close()
            if self.watch is not None:
                self.watch.close()
            viewers = list(self._viewers)
            self._viewers.clear()
        # Tell the keypoint sockets (they close with 4404) and the server (it disconnects
        # the viewers), outside the lock: both call back into other threads.
        self._emit({"type": "closed", "message": f"studio session {self.id} was closed"})
        with self._lock:
            self._listeners.clear()
        if self.on_close is not None:
            self.on_close(self.id, viewers)

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def _touch(self) -> None:
        self.idle_since = None if (self._viewers or self._sockets) else time.monotonic()

    # ------------------------------------------------------------ keypoint input
    def socket_opened(self) -> None:
        with self._lock:
            self._sockets += 1
            self._touch()

    def socket_closed(self) -> None:
        with self._lock:
            self._sockets = max(0, self._sockets - 1)
            self._touch()

    def add_listener(self, listener: Listener) -> None:
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def submit_frame(self, frame: K.KeypointFrame, seq: int | None = None) -> None:
        """Leave a validated frame for the next control tick (replacing an unused one)."""
        now = time.perf_counter()
        with self._frame_lock:
            if self._pending is not None:
                self.frames_superseded += 1
            self._pending = PendingFrame(frame, seq, now)
        self.frame_rate.tick(now)

    def _take_frame(self) -> PendingFrame | None:
        with self._frame_lock:
            pending, self._pending = self._pending, None
        return pending

    def _emit(self, message: dict[str, Any]) -> None:
        for listener in list(self._listeners):
            try:
                listener(message)
            except Exception:  # one broken socket must not stop the control loop
                log.exception("session %s: a listener failed", self.id)

    # ------------------------------------------------------------ commands
    def reset(self, seed: int | None = None) -> dict[str, Any]:
        """New initial state from `seed` (default: the next seed); refused while recording."""
        with self._lock:
            if self.recorder.state == "recording":
                raise SessionError("stop the recording before resetting")
            if seed is None:
                seed = self.settings.seed + 1
            self.settings = self.settings.replace(seed=int(seed))
            state = initial_state(self.task, int(seed))  # the scene seed N names everywhere
            self.sim.reset(state)
            if self.retargeter is not None:
                self.retargeter.reset()
            if self.teleop is not None:
                self.teleop.position = self.teleop.wrist_rest.copy()
                self.teleop.rotation = np.eye(3)
                self.teleop.grasp = 0.0
            self._teleop_dirty = True
            self._take_frame()
            self.step_count = 0
            self.goal_steps = 0
            self.goal = False
            self.last_keypoints: np.ndarray | None = None
            self.ghost: np.ndarray | None = None
            self.ghost_confidence = 1.0
            self._recent_frames: collections.deque = collections.deque(maxlen=CALIBRATION_BUFFER)
            self.last_frame_at: float | None = None  # perf_counter of the last tracked frame
            self.tracking_error_m: float | None = None
            self._tip_landmarks = np.asarray(TIP_LANDMARKS)
            self._tip_sites = np.asarray([mujoco.mj_name2id(
                self.sim.model, mujoco.mjtObj.mjOBJ_SITE, LANDMARK_FRAMES[i][0])
                for i in TIP_LANDMARKS])
            self._hold_target = self.sim.data.qpos[self._actuated_qpos].copy()
            if self.mode == "live":
                self._push_scene(force=True)
            for viewer in list(self._viewers.values()):
                if viewer.gui is not None:
                    viewer.gui.on_reset()
            return {"seed": int(seed), "init_state": {k: v.tolist() for k, v in state.items()}}

    def configure(self, **changes: Any) -> SessionSettings:
        """Change settings. Task, control mode, PSO and episode-length changes rebuild the
        simulation and retargeter (a fresh seeded reset); they are refused while an episode
        is being recorded or waits to be saved or discarded."""
        with self._lock:
            if self.recorder.state == "recording":
                raise SessionError("stop the recording before changing settings")
            new = self.settings.replace(**changes)
            rebuild_keys = ("task", "control_mode", "pso_enabled", "pso", "max_record_steps")
            rebuild = any(getattr(new, k) != getattr(self.settings, k) for k in rebuild_keys)
            if rebuild and self.recorder.state == "stopped":
                raise SessionError("save or discard the recorded episode before changing the "
                                   "task, control mode or PSO settings")
            task_changed = new.task != self.settings.task
            recalibrate = (new.input_source != self.settings.input_source
                           or new.demonstrator != self.settings.demonstrator)
            self.settings = new
            if rebuild:
                self._end_watch()
                self.playback = None
                self.mode = "live"
                self._build()
            elif recalibrate and self.retargeter is not None:
                # Teleop drives the robot-sized hand (identity); tracked hands use the
                # demonstrator's calibration. Neither needs a new simulation.
                self.retargeter.calibration = self._calibration()
                self.retargeter.reset()
                self._teleop_dirty = True
            if task_changed:
                for viewer in list(self._viewers.values()):
                    self._rebuild_viewer_scene(viewer)
            for viewer in list(self._viewers.values()):
                if viewer.gui is not None:
                    viewer.gui.on_settings()
            return self.settings

    def set_teleop(self, *, position: np.ndarray | None = None, wxyz: np.ndarray | None = None,
                   grasp: float | None = None) -> None:
        """Wrist pose (world, metres / quaternion wxyz) and grasp amount (0–1) of teleop."""
        with self._lock:
            if self.teleop is None:
                raise SessionError(self.live_error or "teleoperation is not available")
            if position is not None:
                p = np.asarray(position, dtype=np.float64)
                if p.shape != (3,) or not np.all(np.isfinite(p)):
                    raise SettingsError("teleop position must be 3 finite numbers (metres)")
                self.teleop.position = p
            if wxyz is not None:
                q = np.asarray(wxyz, dtype=np.float64)
                if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
                    raise SettingsError("teleop orientation must be a non-zero quaternion wxyz")
                self.teleop.rotation = quat_to_matrix(q)
            if grasp is not None:
                if not (math.isfinite(grasp) and 0.0 <= grasp <= 1.0):
                    raise SettingsError(f"grasp must be in [0, 1], got {grasp}")
                self.teleop.grasp = float(grasp)
            self._teleop_dirty = True

    # ------------------------------------------------------------ control loop
    def _run(self) -> None:
        period = 1.0 / self.settings.control_rate_hz
        next_tick = time.perf_counter()
        self.real_time.restart(next_tick)
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as exc:  # keep the session alive; report what failed
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("session %s: control tick failed", self.id)
                self._emit({"type": "error", "code": "internal", "message": self.last_error})
            period = 1.0 / self.settings.control_rate_hz
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay < -period:  # fell behind (PSO, a slow machine): do not burst to catch up
                next_tick = time.perf_counter()
            elif delay > 0:
                self._stop.wait(delay)

    def tick(self) -> None:
        """One control step (live), one replay step (playback) or one policy step (watch)."""
        messages: list[dict[str, Any]] = []
        with self._lock:
            if self.mode == "live":
                messages = self._live_tick()
            elif self.mode == "playback" and self.playback is not None:
                if self.playback.playing:
                    self.playback.advance()
            elif self.mode == "watch" and self.watch is not None and self.watch.playing:
                self.watch.step()
            now = time.perf_counter()
            self.control_rate.tick(now)
            self._push_scene()
            if now - self._last_status_push > 0.25:
                self._last_status_push = now
                for viewer in list(self._viewers.values()):
                    if viewer.gui is not None:
                        viewer.gui.update_status()
        for message in messages:
            self._emit(message)

    def _hold_tick(self) -> list[dict[str, Any]]:
        """A live tick of a task the retargeter cannot drive: the hand holds its pose."""
        messages: list[dict[str, Any]] = []
        pending = self._take_frame()
        if pending is not None:
            messages.append({"type": "error", "code": "not_supported", "seq": pending.seq,
                             "message": self.live_error})
        if self.task.velocity_kv is None:
            self.sim.apply(self.task.unscale_ctrl(self._hold_target))
        else:  # velocity servos: the velocity command that steers back to the held pose
            if self._hold_control is None:
                self._hold_control = make_control("velocity")
                self._hold_control.configure(self.sim)
            self.sim.apply(self._hold_control.command(self.sim, self._hold_target,
                                                      np.zeros_like(self._hold_target)))
        _reward, goal = self.task.reward(self.sim.model, self.sim.data)
        self.step_count += 1
        self.goal = bool(goal)
        self.goal_steps += int(goal)
        return messages

    def _live_tick(self) -> list[dict[str, Any]]:
        if self.retargeter is None or self.control is None or self.teleop is None:
            return self._hold_tick()
        messages: list[dict[str, Any]] = []
        pending: PendingFrame | None = None
        frame: K.KeypointFrame | None = None
        if self.settings.input_source == "teleop":
            self._take_frame()  # tracker frames are ignored while teleoperating
            # A frame every tick, like a tracker at the control rate: the retargeter's
            # filter then converges on the gizmo pose instead of holding a filtered step.
            if self._teleop_dirty or self._teleop_frame is None:
                self._teleop_frame = self.teleop.keypoints()
                self._teleop_dirty = False
            self._teleop_t += 1.0 / self.settings.control_rate_hz
            frame = K.KeypointFrame(keypoints=self._teleop_frame, t=self._teleop_t)
        else:
            pending = self._take_frame()
            frame = pending.frame if pending is not None else None
        timings = StepTimings()
        action = None
        if frame is not None:
            try:
                action, timings = self.retargeter.step(frame)
                self.frames_accepted += 1
                if self.settings.input_source != "teleop":
                    self.last_keypoints = frame.keypoints
                    self.last_frame_at = time.perf_counter()
                    self._recent_frames.append((frame.t, frame.keypoints))
                self.ghost = self._ghost(frame)
                self.ghost_confidence = float(np.mean(frame.confidence))
            except K.KeypointError as exc:
                self.frames_rejected += 1
                messages.append({"type": "error", "code": "bad_keypoints",
                                 "seq": pending.seq if pending else None, "message": str(exc)})
                pending = None
        if action is None:
            if self.retargeter.q_target is not None:
                action, timings = self.retargeter.step(None)
            else:  # nothing tracked yet: hold the initial pose
                action = self.control.command(self.sim, self._hold_target,
                                              np.zeros_like(self._hold_target))
        self.last_timings = timings
        recording = self.recorder.state == "recording"
        if recording:  # what the step starts from (observations are only needed for demos)
            observation = self.sim.observe()
            qpos, qvel = self.sim.data.qpos.copy(), self.sim.data.qvel.copy()
        self.control.apply(self.sim, action)
        if self.ghost is not None and frame is not None:
            # Retargeting error: how far the robot's fingertips are from the tracked ones.
            tips = self.sim.data.site_xpos[self._tip_sites]
            self.tracking_error_m = float(np.mean(np.linalg.norm(
                self.ghost[self._tip_landmarks] - tips, axis=1)))
        reward, goal = self.task.reward(self.sim.model, self.sim.data)
        self.step_count += 1
        self.goal = bool(goal)
        self.goal_steps += int(goal)
        if recording:
            stopped = self.recorder.record_step(
                observation, action, reward, goal, qpos, qvel,
                None if self.settings.input_source == "teleop" else self.last_keypoints,
                timings.pso_active, self.sim.observe())
            if stopped:
                messages.append({"type": "recording", **self.recording_status(),
                                 "reason": "max_steps"})
        if pending is not None:
            # Push the pose this frame produced now (not at the next tick), within the
            # scene-rate cap; the state reply goes out after it is queued for the viewers.
            pushed_at = self._push_scene()
            messages.append(self._state_message(pending, timings, pushed_at))
        return messages

    def _state_message(self, pending: PendingFrame, timings: StepTimings,
                       pushed_at: float | None) -> dict[str, Any]:
        sim = self.sim
        palm = self.task.palm_position(sim.data)
        obj = self.task.object_position(sim.model, sim.data)
        return {
            "type": "state", "seq": pending.seq, "t": pending.frame.t, "step": self.step_count,
            "server_ms": round((time.perf_counter() - pending.received) * 1e3, 3),
            # perf_counter when this frame's pose was queued for the viewers (None: the scene
            # rate cap deferred it to the next push); viser stamps its batches with the same
            # clock, which lets a client measure keypoint-in → pose-out.
            "scene_time": pushed_at,
            "palm": np.round(palm, 5).tolist(),
            "palm_object_m": round(float(np.linalg.norm(palm - obj)), 5),
            "pso_active": timings.pso_active, "goal": self.goal,
            "success": self.success,
            "recording": self.recorder.state == "recording",
            "recorded_steps": self.recorder.length,
            "retarget_ms": round(timings.total_ms, 3),
            "tracking": self.tracking(),
            "tracking_error_mm": (None if self.tracking_error_m is None
                                  else round(self.tracking_error_m * 1e3, 1)),
        }

    # ------------------------------------------------------------ status
    @property
    def success(self) -> bool:
        return self.task.config.succeeded(self.goal_steps)

    def status_distance(self) -> float:
        """Palm–object distance in the displayed simulation, metres."""
        sim = self._display_sim()
        palm = self.task.palm_position(sim.data)
        return float(np.linalg.norm(palm - self.task.object_position(sim.model, sim.data)))

    def status(self) -> dict[str, Any]:
        with self._lock:
            now = time.perf_counter()
            sim = self._display_sim()
            palm = self.task.palm_position(sim.data)
            obj = self.task.object_position(sim.model, sim.data)
            out = {
                "id": self.id, "mode": self.mode, "settings": self.settings.to_dict(),
                "step": self.step_count, "goal": self.goal, "goal_steps": self.goal_steps,
                "success": self.success,
                "palm_object_m": float(np.linalg.norm(palm - obj)),
                "pso_active": bool(self.last_timings.pso_active),
                "control_rate_hz": self.control_rate.rate(now),
                # Slow motion, said on the page rather than suffered silently.
                "real_time": self.real_time.update(self.control_rate.rate(now),
                                                   self.settings.control_rate_hz, now),
                "keypoint_rate_hz": self.frame_rate.rate(now),
                "frames_accepted": self.frames_accepted,
                "frames_superseded": self.frames_superseded,
                "frames_rejected": self.frames_rejected,
                "recording": self.recording_status(),
                "viewers": len(self._viewers), "sockets": self._sockets,
                "last_error": self.last_error, "live_error": self.live_error,
                "playback": self.playback.status() if self.playback is not None else None,
                "watch": self.watch.status() if self.watch is not None else None,
                "tracking": self.tracking(now),
                "tracking_error_mm": (None if self.tracking_error_m is None
                                      else round(self.tracking_error_m * 1e3, 1)),
            }
            return out
