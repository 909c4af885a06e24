"""Recording in a studio session: start, stop, discard and save an episode of live
demonstration, with what the demo stores about how it was made (task, demonstrator, input,
control mode, PSO settings, the retargeter's control, calibration and workspace).

`SessionRecording` is a part of `StudioSession` (a base class) kept in a module of its own: it
works on the session's state under the session's lock. Must not import FastAPI.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from backend.sim.env import Simulation
from backend.sim.quality import take_quality
from backend.studio.recorder import Recorder, RecorderError, RecordingMeta
from backend.studio.settings import SessionError, SessionSettings

log = logging.getLogger(__name__)


class SessionRecording:
    """The recording controls of a `StudioSession` (see the module docstring)."""

    # The session's state these methods use (set by StudioSession.__init__ / _build).
    _lock: threading.RLock
    id: str
    settings: SessionSettings
    store: Any
    sim: Simulation
    task: Any
    mode: str
    recorder: Recorder
    retargeter: Any
    control: Any
    live_error: str | None

    def _recording_meta(self) -> RecordingMeta:
        s = self.settings
        assert self.retargeter is not None and self.control is not None
        return RecordingMeta(
            task=s.task, demonstrator=s.demonstrator, input_source=s.input_source,
            control_mode=s.control_mode, pso_enabled=s.pso_enabled,
            pso_settings=s.pso_config().to_dict() if s.pso_enabled else {},
            extra={"studio_session": self.id, "seed": s.seed,
                   "control_rate_hz": s.control_rate_hz,
                   "retarget": {"control": self.control.to_dict(),
                                "target_rate_cutoff_hz":
                                    self.retargeter.config.target_rate_cutoff_hz,
                                "calibration": self.retargeter.calibration.to_dict(),
                                "workspace": self.retargeter.workspace.to_dict()}})

    def recording_status(self) -> dict[str, Any]:
        """The recorder's status and whether its steps meet the task's success rule (what an
        auto-save loop decides on)."""
        status = self.recorder.status()
        return {**status, "success": self.task.config.succeeded(status["goal_steps"])}

    def record_start(self) -> dict[str, Any]:
        with self._lock:
            if self.mode != "live":
                raise SessionError(f"recording needs live mode; the session is in {self.mode}")
            if self.retargeter is None:
                raise SessionError(self.live_error or "live input is not available")
            try:
                self.recorder.start(self.sim.get_state(), self._recording_meta())
            except RecorderError as exc:
                raise SessionError(str(exc)) from exc
            return self.recording_status()

    def record_stop(self) -> dict[str, Any]:
        """Stop; the status carries the take's quality report (does it train?), so the
        demonstrator hears it before deciding to save, trim or re-record."""
        with self._lock:
            self.recorder.stop()
            status = self.recording_status()
            if self.recorder.length > 0:
                meta = self.recorder.meta
                typical = None if self.store is None or meta is None else \
                    self.store.demos.typical_jitter(meta.task, meta.control_mode,
                                                    meta.store_source)
                status["quality"] = take_quality(self.recorder.trajectory(),
                                                 typical_jitter=typical)
            return status

    def record_discard(self) -> dict[str, Any]:
        with self._lock:
            dropped = self.recorder.discard()
            return {**self.recording_status(), "dropped_steps": dropped}

    def record_save(self, *, tags: list[str] | None = None, notes: str = "") -> dict[str, Any]:
        """Store the episode (atomic); returns {demo_id, steps, quality}."""
        if self.store is None:
            raise SessionError("this session has no store to save into")
        with self._lock:
            steps = self.recorder.length
            try:
                demo_id = self.recorder.save(self.store, tags=tags, notes=notes)
            except RecorderError as exc:
                raise SessionError(str(exc)) from exc
            log.info("session %s saved demo %d (%d steps)", self.id, demo_id, steps)
            return {"demo_id": demo_id, "steps": steps,
                    "quality": self.store.demos.get(demo_id).quality}
