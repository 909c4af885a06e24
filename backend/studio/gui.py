"""The studio's viser GUI for one client: controls, status, teleop gizmo, playback controls.

Every control calls a `StudioSession` method (the same ones the REST routes call), so the GUI
and the page's side panel can never disagree about what a command does. Server-side value
assignments also fire viser's `on_update` callbacks (with `event.client` None); those are
ignored, so refreshing a widget never re-issues its command. Errors from a command are shown
as a notification in the client that issued it.

Must not import FastAPI.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.sim import tasks as task_registry
from backend.store import StoreError
from backend.studio.settings import INPUT_SOURCES, PSO_LIMITS, SessionError

if TYPE_CHECKING:
    from backend.studio.session import StudioSession, Viewer

log = logging.getLogger(__name__)


def _from_client(event: Any) -> bool:
    return getattr(event, "client", None) is not None


class StudioGui:
    """GUI widgets of one viewer, bound to its session."""

    def __init__(self, session: StudioSession, viewer: Viewer) -> None:
        self.session = session
        self.viewer = viewer
        self.client = viewer.client
        gui = self.client.gui
        s = session.settings
        self.status = gui.add_markdown("…")
        with gui.add_folder("Episode"):
            self.task = gui.add_dropdown("Task", task_registry.task_names(), initial_value=s.task)
            self.seed = gui.add_number("Seed", s.seed, min=0, step=1)
            self.reset = gui.add_button("Reset (seeded)")
            self.demonstrator = gui.add_text("Demonstrator", s.demonstrator)
            self.record = gui.add_button("Record")
            self.stop = gui.add_button("Stop")
            self.save = gui.add_button("Save")
            self.discard = gui.add_button("Discard")
        with gui.add_folder("Input"):
            self.source = gui.add_dropdown("Source", INPUT_SOURCES, initial_value=s.input_source)
            self.control = gui.add_dropdown("Control", ("position", "velocity"),
                                            initial_value=s.control_mode)
            self.grasp = gui.add_slider("Grasp (teleop)", 0.0, 1.0, 0.01, 0.0)
        with gui.add_folder("PSO"):
            self.pso = gui.add_checkbox("PSO assist", s.pso_enabled)
            pso = s.pso_config()
            # The sliders' ranges are the limits the session accepts (one table of them).
            lo, hi = PSO_LIMITS["n_particles"]
            self.particles = gui.add_number("Particles", pso.n_particles, min=lo, max=hi, step=1)
            lo, hi = PSO_LIMITS["iterations"]
            self.iterations = gui.add_number("Iterations", pso.iterations, min=lo, max=hi, step=1)
            self.apply_pso = gui.add_button("Apply PSO settings")
        with gui.add_folder("Playback", expand_by_default=False):
            self.demo_id = gui.add_number("Demo id", 1, min=1, step=1)
            self.replay = gui.add_button("Replay demo")
            self.scrub = gui.add_slider("Step", 0, 1, 1, 0, disabled=True)
            self.playing = gui.add_checkbox("Play", False)
            self.run_id = gui.add_number("Run id", 1, min=1, step=1)
            self.watch = gui.add_button("Watch run")
            self.reward = gui.add_button("Show learned reward")
            self.hide_reward = gui.add_button("Hide learned reward")
            self.live = gui.add_button("Back to live")
        self.gizmo: Any = None
        self._bind()
        self.on_settings()

    # ------------------------------------------------------------ helpers
    def _run(self, event: Any, command: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (SessionError, StoreError, ValueError, KeyError, LookupError) as exc:
            message = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
            client = getattr(event, "client", None) or self.client
            client.add_notification(title="Studio", body=message, color="red",
                                    auto_close_seconds=6.0)
            return None

    def _bind(self) -> None:
        s = self.session

        @self.task.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.configure, task=self.task.value)

        @self.reset.on_click
        def _(event: Any) -> None:
            self._run(event, s.reset, int(self.seed.value))

        @self.demonstrator.on_update
        def _(event: Any) -> None:
            if _from_client(event) and self.demonstrator.value.strip():
                self._run(event, s.configure, demonstrator=self.demonstrator.value.strip())

        @self.record.on_click
        def _(event: Any) -> None:
            self._run(event, s.record_start)

        @self.stop.on_click
        def _(event: Any) -> None:
            self._run(event, s.record_stop)

        @self.save.on_click
        def _(event: Any) -> None:
            result = self._run(event, s.record_save)
            if result is not None:
                self.client.add_notification(
                    title="Saved", body=f"demo {result['demo_id']} ({result['steps']} steps)",
                    auto_close_seconds=4.0)

        @self.discard.on_click
        def _(event: Any) -> None:
            self._run(event, s.record_discard)

        @self.source.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.configure, input_source=self.source.value)

        @self.control.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.configure, control_mode=self.control.value)

        @self.grasp.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.set_teleop, grasp=float(self.grasp.value))

        @self.pso.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.configure, pso_enabled=bool(self.pso.value))

        @self.apply_pso.on_click
        def _(event: Any) -> None:
            pso = {**s.settings.pso, "n_particles": int(self.particles.value),
                   "iterations": int(self.iterations.value)}
            self._run(event, s.configure, pso=pso)

        @self.replay.on_click
        def _(event: Any) -> None:
            self._run(event, s.play_demo, int(self.demo_id.value))

        @self.scrub.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.seek, int(self.scrub.value))

        @self.playing.on_update
        def _(event: Any) -> None:
            if _from_client(event):
                self._run(event, s.set_playing, bool(self.playing.value))

        @self.watch.on_click
        def _(event: Any) -> None:
            self._run(event, s.watch_run, int(self.run_id.value))

        @self.reward.on_click
        def _(event: Any) -> None:
            self._run(event, s.show_reward_field, int(self.run_id.value))

        @self.hide_reward.on_click
        def _(event: Any) -> None:
            self._run(event, s.show_reward_field, None)

        @self.live.on_click
        def _(event: Any) -> None:
            self._run(event, s.go_live)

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
        self.grasp.disabled = not teleop

    # ------------------------------------------------------------ session events
    def on_settings(self) -> None:
        s = self.session.settings
        self.task.value = s.task
        self.source.value = s.input_source
        self.control.value = s.control_mode
        self.pso.value = s.pso_enabled
        self.seed.value = s.seed
        if self.demonstrator.value != s.demonstrator:
            self.demonstrator.value = s.demonstrator
        self._sync_gizmo()

    def on_reset(self) -> None:
        self.seed.value = self.session.settings.seed
        self.grasp.value = 0.0
        if self.gizmo is not None and self.session.teleop is not None:
            self.gizmo.position = self.session.teleop.position.copy()
            self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)

    def on_scene_rebuilt(self) -> None:
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        self._sync_gizmo()

    def on_playback(self) -> None:
        playback = self.session.playback
        if playback is not None:
            self.scrub.max = max(1, playback.length - 1)
            self.scrub.value = playback.index
            self.scrub.disabled = False
        else:
            self.scrub.disabled = True
        self.playing.value = False
        self._sync_gizmo()

    def update_status(self) -> None:
        """Refresh the status text (called by the control loop a few times a second)."""
        st = self.session
        rec = st.recorder.status()
        lines = [f"**{st.settings.task}** · {st.mode} · {st.settings.input_source} · "
                 f"{st.settings.control_mode}",
                 f"steps {st.step_count} · goal steps {st.goal_steps} · "
                 f"{'**success**' if st.success else 'no success yet'}",
                 f"hand–object {st.status_distance():.3f} m · PSO "
                 f"{'**active**' if st.last_timings.pso_active else 'idle'}"
                 f"{'' if st.settings.pso_enabled else ' (off)'}",
                 f"control {st.control_rate.rate_now():.0f} Hz · keypoints "
                 f"{st.frame_rate.rate_now():.0f} Hz",
                 f"recording: {rec['state']} ({rec['steps']}/{rec['max_steps']} steps)"]
        playback = st.playback
        if playback is not None:
            lines.append(f"replaying demo {playback.demo_id}: step {playback.index + 1}/"
                         f"{playback.length}")
            if int(self.scrub.value) != playback.index:
                self.scrub.value = playback.index
        if st.watch is not None:
            w = st.watch
            lines.append(f"watching run {w.run_id} ({w.which}): episode {w.episodes + 1}, "
                         f"step {w.t}, successes {w.successes}")
        text = "  \n".join(lines)
        if self.status.content != text:
            self.status.content = text
