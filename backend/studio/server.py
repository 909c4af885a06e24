"""The embedded viser server and the registry of studio sessions.

`StudioServer.start()` runs one `viser.ViserServer` on 127.0.0.1 (never 0.0.0.0: the browser
reaches it only through our app's relay, which is where auth is enforced) inside the API
process; the FastAPI lifespan starts and stops it.

How a browser's viser client finds its session: the studio page creates a session over REST
(`SessionRegistry.create`, capped at `max_studio_sessions`), then opens viser's client with
`?websocket=ws://<our app>/viser/ws/<session id>`. Our relay accepts that socket and opens
its own connection to viser at `ws://127.0.0.1:<viser port>/<relay secret>/<session id>`.
viser hands every connection to `on_client_connect`; the path of that upstream connection
(read from viser's live-connection table) names the session, so the client's per-client
scene (`client.scene`) and GUI (`client.gui`) are built by that session. Connections without
the relay's secret (e.g. a local process talking to the viser port directly) are closed.

Must not import FastAPI.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

import viser

from backend.sim import constants as C
from backend.studio.session import StudioSession
from backend.studio.settings import SessionError, SessionSettings

log = logging.getLogger(__name__)


class SessionLimitError(SessionError):
    """The cap on concurrent studio sessions is reached."""


class SessionNotFound(SessionError, KeyError):
    """No session with that id (never created, closed, or reaped)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "session not found"


class SessionRegistry:
    """Live sessions by id, with the concurrency cap and reaping of abandoned sessions.

    A session is abandoned when it has had neither a viser client nor a keypoint socket for
    `idle_timeout_s` (a reloaded or closed page): it is closed and its unsaved episode dropped.
    """

    def __init__(self, store: Any, *, max_sessions: int, idle_timeout_s: float = 30.0,
                 max_sessions_per_owner: int | None = None,
                 session_factory: Callable[..., StudioSession] = StudioSession,
                 on_close: Callable[[str, list[int]], None] | None = None) -> None:
        self.store = store
        self.on_close = on_close
        self.max_sessions = max_sessions
        self.max_sessions_per_owner = max_sessions_per_owner or max_sessions
        self.idle_timeout_s = idle_timeout_s
        self._factory = session_factory
        self._sessions: dict[str, StudioSession] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None

    def start_reaper(self, period_s: float = 2.0) -> None:
        def run() -> None:
            while not self._stop.wait(period_s):
                self.reap()

        self._reaper = threading.Thread(target=run, name="studio-reaper", daemon=True)
        self._reaper.start()

    def create(self, settings: SessionSettings, *, owner: str = "local") -> StudioSession:
        """A new running session owned by `owner`; SessionLimitError when the cap is reached."""
        with self._lock:
            if len(self._sessions) >= self.max_sessions:
                raise SessionLimitError(
                    f"all {self.max_sessions} studio sessions are in use; close one or raise "
                    "max_studio_sessions")
            mine = sum(1 for other in self._sessions.values() if other.owner == owner)
            if mine >= self.max_sessions_per_owner:
                raise SessionLimitError(
                    f"{owner!r} already has {mine} studio sessions open, the most one token may "
                    f"have (max_studio_sessions_per_token); close one first")
            session_id = secrets.token_urlsafe(12)
            # Build under the lock so two concurrent creates cannot both pass the cap.
            session = self._factory(session_id, settings, store=self.store, owner=owner)
            session.on_close = self.on_close
            self._sessions[session_id] = session
        session.start()
        log.info("studio session %s created (%s, %s)", session_id, settings.task,
                 settings.input_source)
        return session

    def get(self, session_id: str) -> StudioSession:
        with self._lock:
            session = self._sessions.get(session_id)
        if session is None:
            raise SessionNotFound(f"studio session {session_id!r} does not exist (closed or expired)")
        return session

    def find(self, session_id: str) -> StudioSession | None:
        with self._lock:
            return self._sessions.get(session_id)

    def list(self) -> list[StudioSession]:
        with self._lock:
            return list(self._sessions.values())

    def close(self, session_id: str) -> None:
        with self._lock:
            session = self._sessions.pop(session_id, None)
        if session is None:
            raise SessionNotFound(f"studio session {session_id!r} does not exist (closed or expired)")
        session.close()
        log.info("studio session %s closed", session_id)

    def reap(self) -> list[str]:
        """Close abandoned sessions; returns their ids."""
        now = time.monotonic()
        with self._lock:
            idle = [sid for sid, s in self._sessions.items()
                    if s.idle_since is not None and now - s.idle_since > self.idle_timeout_s]
            sessions = [self._sessions.pop(sid) for sid in idle]
        for session in sessions:
            log.info("studio session %s abandoned for %.0f s: closed (unsaved episode dropped)",
                     session.id, self.idle_timeout_s)
            session.close()
        return idle

    def close_all(self) -> None:
        self._stop.set()
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for session in sessions:
            session.close()


class StudioServer:
    """viser on 127.0.0.1 plus the session registry; one per API process."""

    def __init__(self, store: Any, *, viser_port: int = 0, max_sessions: int = 8,
                 max_sessions_per_owner: int | None = None, idle_timeout_s: float = 30.0) -> None:
        self.store = store
        self.requested_port = viser_port
        self.sessions = SessionRegistry(store, max_sessions=max_sessions,
                                        max_sessions_per_owner=max_sessions_per_owner,
                                        idle_timeout_s=idle_timeout_s,
                                        on_close=self._session_closed)
        self.secret = secrets.token_urlsafe(16)
        self.viser: viser.ViserServer | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self, *, reap_period_s: float = 2.0) -> None:
        # verbose=False: viser would print its banner and per-connection lines with rich.
        self.viser = viser.ViserServer(host="127.0.0.1", port=self.requested_port, verbose=False)
        # A view of the table from the demonstrator's side; no share button (it would call
        # viser's public share service) and no logo.
        self.viser.initial_camera.position = C.STUDIO_CAMERA_POSITION
        self.viser.initial_camera.look_at = C.STUDIO_CAMERA_LOOK_AT
        self.viser.gui.configure_theme(dark_mode=True, control_width="small", show_logo=False,
                                       show_share_button=False)
        # No shadow maps and no image-based lighting: on software WebGL (no GPU, as on the
        # 2-core reference machine) the page's main thread was busy for ~14 s after the
        # hand appeared (shadow passes and the HDRI's prefiltering); without them ~4 s.
        # The default lights alone still shade the meshes (docs/benchmarks.md, studio).
        self.viser.scene.configure_default_lights(cast_shadow=False)
        self.viser.scene.configure_environment_map(hdri=None)
        self.viser.on_client_connect(self._on_connect)
        self.viser.on_client_disconnect(self._on_disconnect)
        self.sessions.start_reaper(reap_period_s)
        log.info("viser studio scene server on 127.0.0.1:%d (relayed at /viser/)", self.port)

    def stop(self) -> None:
        self.sessions.close_all()
        if self.viser is not None:
            self.viser.stop()
            self.viser = None

    @property
    def port(self) -> int:
        if self.viser is None:
            raise RuntimeError("the studio server is not running")
        return int(self.viser.get_port())

    def upstream_url(self, session_id: str) -> str:
        """Where the relay connects for a session's viser client."""
        return f"ws://127.0.0.1:{self.port}/{self.secret}/{session_id}"

    # ------------------------------------------------------------ client mapping
    def _upstream_connection(self, client_id: int) -> Any:
        # viser 1.1 keeps the raw websockets connection per client id; it is the only place
        # that knows which URL (hence which session) a client connected with. Pinned viser
        # version; tests/test_studio_server.py breaks loudly if this moves.
        websock_server = self.viser._websock_server  # type: ignore[union-attr]
        return websock_server._live_connections.get(client_id)

    def _session_of(self, client: viser.ClientHandle) -> StudioSession | None:
        connection = self._upstream_connection(client.client_id)
        if connection is None:
            return None
        parts = [p for p in connection.request.path.split("?")[0].split("/") if p]
        if len(parts) != 2 or not secrets.compare_digest(parts[0], self.secret):
            return None
        return self.sessions.find(parts[1])

    def _on_connect(self, client: viser.ClientHandle) -> None:
        session = self._session_of(client)
        if session is None:
            log.warning("viser client %d did not come through the studio relay or names no live "
                        "session: disconnected", client.client_id)
            self._disconnect(client.client_id)
            return
        session.attach_viewer(client)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        for session in self.sessions.list():
            session.detach_viewer(client.client_id)

    def _session_closed(self, session_id: str, viewer_ids: list[int]) -> None:
        # A closed session's viewers would show a frozen scene: drop their connections (the
        # page then sees its session is gone and starts a new one).
        for client_id in viewer_ids:
            self._disconnect(client_id)

    def _disconnect(self, client_id: int) -> None:
        connection = self._upstream_connection(client_id)
        if connection is None or self.viser is None:
            return
        loop = self.viser._event_loop  # viser's own event loop thread owns the connection
        asyncio.run_coroutine_threadsafe(connection.close(4403, "not a studio session"), loop)
