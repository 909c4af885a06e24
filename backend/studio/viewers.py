"""The session's viewers: every viser client attached to a studio session gets its own
`StudioScene` and GUI; poses go out from the control thread at most `scene_rate_hz` times a
second (viser sends at most one batch per 1/60 s anyway), with the overlay (target, goal,
PSO, the tracked-hand ghost) of the mode the session is in.

`SessionViewers` is a part of `StudioSession` (a base class) kept in a module of its own: it
works on the session's state under the session's lock. Must not import FastAPI.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from backend.sim.env import Simulation
from backend.studio.scene import Overlay, StudioScene
from backend.studio.settings import SessionSettings

log = logging.getLogger(__name__)


@dataclass
class Viewer:
    """One viser client attached to the session: its scene and GUI."""

    client: Any
    scene: StudioScene
    gui: Any = None  # backend.studio.gui.StudioGui, built after the scene



class SessionViewers:
    """Viewer attachment and scene pushes of a `StudioSession` (see the module docstring)."""

    # The session's state these methods use (set by StudioSession.__init__ / _build).
    _lock: threading.RLock
    _viewers: dict[int, Viewer]
    _last_push: float
    id: str
    settings: SessionSettings
    sim: Simulation
    task: Any
    mode: str
    watch: Any
    playback: Any
    reward_field: Any

    def attach_viewer(self, client: Any) -> None:
        """Build this session's scene and GUI in a viser client (called from viser's pool)."""
        from backend.studio.gui import StudioGui

        with self._lock:
            if self.closed:
                return
            scene = StudioScene(client, self.settings.task)
            scene.build(self._display_data())
            viewer = Viewer(client=client, scene=scene)
            self._viewers[client.client_id] = viewer
            viewer.gui = StudioGui(self, viewer)
            if self.reward_field is not None:
                scene.set_reward_field(*self.reward_field)
            self._touch()
            self._push_scene(force=True)
        log.info("session %s: viewer %d attached", self.id, client.client_id)

    def detach_viewer(self, client_id: int) -> None:
        with self._lock:
            if self._viewers.pop(client_id, None) is not None:
                log.info("session %s: viewer %d detached", self.id, client_id)
            self._touch()

    @property
    def viewer_count(self) -> int:
        return len(self._viewers)

    def _rebuild_viewer_scene(self, viewer: Viewer) -> None:
        viewer.scene.remove()
        viewer.scene = StudioScene(viewer.client, self.settings.task)
        viewer.scene.build(self._display_data())
        if viewer.gui is not None:
            viewer.gui.on_scene_rebuilt()

    def _display_data(self) -> Any:
        if self.mode == "watch" and self.watch is not None:
            return self.watch.sim.data
        return self.sim.data

    def _display_sim(self) -> Simulation:
        if self.mode == "watch" and self.watch is not None:
            return self.watch.sim
        return self.sim

    def _overlay(self) -> Overlay:
        sim = self._display_sim()
        target = None
        if hasattr(self.task, "target_position"):
            target = self.task.target_position(sim.model, sim.data)
        if self.mode == "live":
            tracking = self.tracking()
            return Overlay(target=target, goal=self.goal, success=self.success,
                           pso_active=self.last_timings.pso_active,
                           palm=self.task.palm_position(sim.data),
                           ghost=None if tracking == "lost" else self.ghost,
                           ghost_low_confidence=tracking == "low_confidence")
        goal, success = False, False
        source = self.playback if self.mode == "playback" else self.watch
        if source is not None:
            goal, success = source.goal, source.success
        return Overlay(target=target, goal=goal, success=success,
                       palm=self.task.palm_position(sim.data))

    def _push_scene(self, force: bool = False) -> float | None:
        """Send the current poses to every viewer (at most `scene_rate_hz` unless forced);
        returns the perf_counter time of the push, None if nothing was pushed."""
        if not self._viewers:
            return None
        now = time.perf_counter()
        if not force and now - self._last_push < 1.0 / self.settings.scene_rate_hz:
            return None
        self._last_push = now
        data = self._display_data()
        overlay = self._overlay()
        for viewer in list(self._viewers.values()):
            try:
                viewer.scene.update(data, overlay)
            except Exception:  # a viewer that went away mid-update; it is detached by viser
                log.exception("session %s: scene update of viewer %d failed", self.id,
                              viewer.client.client_id)
        return now
