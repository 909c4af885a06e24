"""The studio's viser panel for one client: status only, plus the teleop gizmo in the scene.

The studio has one control surface, the page's side panel (frontend/studio/): it sits beside
the webcam preview, has keyboard shortcuts that work while the demonstrator's hand is in the
camera's view (the viser iframe would swallow key presses once clicked), labelled HTML
controls with a focus order, and every control is a REST call the tests drive. The viser panel
used to repeat task, seed, record/stop/save/discard, input, PSO and playback controls, and a
demonstrator could not tell which was the real one; it now shows what the session is doing and
says where the controls are. The wrist gizmo stays in the 3D scene: it is how teleoperation
places the hand, and the page has no other way to give a 6-DoF pose.

Must not import FastAPI.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.retarget.task_registry import RETARGET_TASKS
from backend.studio.settings import SessionError

if TYPE_CHECKING:
    from backend.studio.session import StudioSession
    from backend.studio.viewers import Viewer

log = logging.getLogger(__name__)

#: The panel's last line: where the controls are.
CONTROLS_HINT = ("*Controls: the page's side panel. Keys: Space record / stop, Enter save, "
                 "Esc discard, R reset.*")


class StudioGui:
    """The status panel and teleop gizmo of one viewer, bound to its session."""

    def __init__(self, session: StudioSession, viewer: Viewer) -> None:
        self.session = session
        self.viewer = viewer
        self.client = viewer.client
        self.status = self.client.gui.add_markdown("…")
        self.gizmo: Any = None
        self.on_settings()

    # ------------------------------------------------------------ teleop gizmo
    def _sync_gizmo(self) -> None:
        teleop = (self.session.settings.input_source == "teleop" and self.session.mode == "live"
                  and self.session.teleop is not None)
        if teleop and self.gizmo is None:
            hand = self.session.teleop
            self.gizmo = self.client.scene.add_transform_controls(
                "/studio/teleop/wrist", scale=0.12, position=hand.position.copy(),
                depth_test=False)

            @self.gizmo.on_update
            def _(event: Any) -> None:
                try:
                    self.session.set_teleop(position=np.asarray(self.gizmo.position),
                                            wxyz=np.asarray(self.gizmo.wxyz))
                except SessionError as exc:
                    log.warning("teleop gizmo: %s", exc)
        elif not teleop and self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None

    # ------------------------------------------------------------ session events
    def on_settings(self) -> None:
        self._sync_gizmo()

    def on_reset(self) -> None:
        if self.gizmo is not None and self.session.teleop is not None:
            self.gizmo.position = self.session.teleop.position.copy()
            self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)

    def on_scene_rebuilt(self) -> None:
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        self._sync_gizmo()

    def on_playback(self) -> None:
        self._sync_gizmo()

    def _slow_motion(self) -> str:
        st = self.session
        rt = st.real_time.update(st.control_rate.rate_now(), st.settings.control_rate_hz,
                                 time.perf_counter())
        return f" · **slow motion: {rt['factor']:.0%} of real time**" if rt["behind"] else ""

    def update_status(self) -> None:
        """Refresh the status text (called by the control loop a few times a second)."""
        st = self.session
        rec = st.recorder.status()
        recording = rec["state"]
        if recording == "recording":
            recording = (f"**● recording** {rec['steps']}/{rec['max_steps']} steps "
                         f"({rec['max_steps'] - rec['steps']} left)")
        lines = [f"**{st.settings.task}** · {st.mode} · {st.settings.input_source} · "
                 f"{st.settings.control_mode} · {st.settings.demonstrator}",
                 f"steps {st.step_count} · goal steps {st.goal_steps} · "
                 f"{'**success**' if st.success else 'no success yet'}",
                 f"hand–object {st.status_distance():.3f} m · PSO "
                 f"{'**active**' if st.last_timings.pso_active else 'idle'}"
                 f"{'' if st.settings.pso_enabled else ' (off)'}",
                 f"control {st.control_rate.rate_now():.0f} Hz · keypoints "
                 f"{st.frame_rate.rate_now():.0f} Hz{self._slow_motion()}",
                 f"recording: {recording}"]
        playback = st.playback
        if playback is not None:
            lines.append(f"replaying demo {playback.demo_id}: step {playback.index + 1}/"
                         f"{playback.length}")
        if st.watch is not None:
            w = st.watch
            lines.append(f"watching run {w.run_id} ({w.which}): episode {w.episodes + 1}, "
                         f"step {w.t}, successes {w.successes}")
        entry = RETARGET_TASKS.get(st.settings.task)
        if entry is not None:
            lines.append(f"*How to: {entry.how_to}*")
        lines.append(CONTROLS_HINT)
        text = "  \n".join(lines)
        if self.status.content != text:
            self.status.content = text
