"""The session's modes besides live demonstration: `playback` (a stored demo scrubbed or
played in the scene) and `watch` (a trained policy acting in the session's own simulation),
and the learned-reward point field; `go_live` returns to demonstrating.

`SessionModes` is a part of `StudioSession` (its base class) kept in a module of its own: it
works on the session's state under the session's lock. Must not import FastAPI.
"""

from __future__ import annotations

import threading
from typing import Any

from backend.sim import tasks as task_registry
from backend.studio.settings import SessionError, SessionSettings


class SessionModes:
    """Mode changes of a `StudioSession` (see the module docstring)."""

    # The session's state these methods use (set by StudioSession.__init__ / _build).
    _lock: threading.RLock
    store: Any
    settings: SessionSettings
    mode: str
    playback: Any
    watch: Any
    reward_field: Any

    def play_demo(self, demo_id: int) -> dict[str, Any]:
        from backend.studio.playback import DemoPlayback

        if self.store is None:
            raise SessionError("this session has no store to load demos from")
        with self._lock:
            if self.recorder.state == "recording":
                raise SessionError("stop the recording before replaying a demo")
            record = self.store.demos.get(demo_id)
            if (record.task, record.control_mode) != (self.settings.task,
                                                      self.settings.control_mode):
                self.configure(task=record.task, control_mode=record.control_mode)
            playback = DemoPlayback(self.task, self.sim, self.store.demos.load(demo_id),
                                    demo_id=demo_id)
            self._end_watch()
            self.playback = playback
            self.mode = "playback"
            playback.seek(0)
            self._push_scene(force=True)
            for viewer in list(self._viewers.values()):
                if viewer.gui is not None:
                    viewer.gui.on_playback()
            return playback.status()

    def seek(self, step: int) -> dict[str, Any]:
        with self._lock:
            if self.mode != "playback" or self.playback is None:
                raise SessionError("no demo is being replayed; select one first")
            self.playback.seek(step)
            self._push_scene(force=True)
            return self.playback.status()

    def set_playing(self, playing: bool) -> dict[str, Any]:
        with self._lock:
            if self.mode == "playback" and self.playback is not None:
                self.playback.playing = bool(playing)
                return self.playback.status()
            if self.mode == "watch" and self.watch is not None:
                self.watch.playing = bool(playing)
                return self.watch.status()
            raise SessionError("nothing to play: replay a demo or watch a run first")

    def watch_run(self, run_id: int, which: str = "final", seed: int | None = None
                  ) -> dict[str, Any]:
        from backend.studio.playback import PolicyWatch, load_run_policy

        if self.store is None:
            raise SessionError("this session has no store to load runs from")
        with self._lock:
            if self.recorder.state == "recording":
                raise SessionError("stop the recording before watching a run")
            task_name, overrides, policy = load_run_policy(self.store, run_id, which)
            control = str(overrides.get("control", "position"))
            if (task_name, control) != (self.settings.task, self.settings.control_mode):
                self.configure(task=task_name, control_mode=control)
            # The policy's own MDP (e.g. a run's shorter horizon); the scene shows the same
            # model, since the settings change nothing a viewer draws.
            task = self.task if not overrides else task_registry.load(task_name, **overrides)
            watch = PolicyWatch(task, policy, run_id=run_id, which=which,
                                seed=self.settings.seed if seed is None else seed)
            self._end_watch()
            self.playback = None
            self.watch = watch
            self.mode = "watch"
            self._push_scene(force=True)
            for viewer in list(self._viewers.values()):
                if viewer.gui is not None:
                    viewer.gui.on_playback()
            return watch.status()

    def _end_watch(self) -> None:
        if self.watch is not None:
            self.watch.close()
            self.watch = None

    def go_live(self) -> dict[str, Any]:
        """Back to live demonstration from playback or watch (a fresh reset)."""
        with self._lock:
            self._end_watch()
            self.playback = None
            self.mode = "live"
            self.reset(self.settings.seed)
            for viewer in list(self._viewers.values()):
                if viewer.gui is not None:
                    viewer.gui.on_playback()
            return self.status()

    def show_reward_field(self, run_id: int | None) -> dict[str, Any]:
        """Show a run's learned reward around the target as coloured points (None hides)."""
        from backend.studio.playback import reward_field_for_run

        with self._lock:
            if run_id is None:
                self.reward_field = None
                info: dict[str, Any] = {"shown": False}
            else:
                if self.store is None:
                    raise SessionError("this session has no store to load runs from")
                target = self.task.target_position(self.sim.model, self.sim.data) if hasattr(
                    self.task, "target_position") else None
                points, values, info = reward_field_for_run(self.store, run_id, self.task,
                                                            self.sim, target)
                self.reward_field = (points, values)
                info = {"shown": True, **info}
            for viewer in list(self._viewers.values()):
                field_ = self.reward_field
                viewer.scene.set_reward_field(*(field_ if field_ else (None, None)))
            return info
