"""The studio: its page, viser's client and relayed socket, the keypoint WebSocket, REST helpers.

* `GET /studio` — the page (frontend/studio/): viser view + side panel with webcam tracking.
* `GET /viser/` — the installed viser package's own client build (client and server versions
  must match), and `WS /viser/ws/{session}` — the relay to the embedded viser server on
  127.0.0.1, so the user needs one URL and one port, and auth covers the scene too.
* `WS /ws/studio/{session}` — keypoint frames in, state/error replies out (protocol below and
  in the README, "Keypoint stream protocol").
* `GET /static/mediapipe/{file}` — MediaPipe Hands (npm `@mediapipe/hands`) served by us.
* `/api/studio/sessions…` — create/list/close sessions, settings, reset, recording,
  teleoperation, demo playback, watching a run, the learned-reward field.

Every route needs a token (demonstrator role; watching runs and reward fields: researcher),
and a session is only visible to the principal that created it (or an admin).

Keypoint protocol (JSON text messages, one object each)::

    → {"type": "keypoints", "seq": 17, "t": 12.345, "keypoints": [[x, y, z] × 21],
       "confidence": [c × 21], "handedness": "right"}          (metres, MediaPipe order)
    → {"type": "hello", "source": "stream" | "webcam"}        (optional; sets the input)
    → {"type": "ping", "t0": …}                                → {"type": "pong", …}
    → {"type": "status"}                                       → {"type": "status", …}
    ← {"type": "welcome", "session": …, "task": …, "control_rate_hz": …, "rate_limit_hz": …}
    ← {"type": "state", "seq": 17, "t": 12.345, "step": …, "palm": [x, y, z], …}
    ← {"type": "error", "code": "bad_json" | "bad_keypoints" | "rate_limited" | …,
       "message": "…", "seq": 17}
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, WebSocket, status
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.websockets import WebSocketDisconnect

from backend.api.auth import Principal, require, websocket_principal
from backend.core.config import Settings, frontend_dir
from backend.retarget import keypoints as K
from backend.store.db import SQLITE_INT_MAX

log = logging.getLogger(__name__)

router = APIRouter(tags=["studio"])

FRONTEND = frontend_dir() / "studio"
MEDIAPIPE = frontend_dir() / "node_modules" / "@mediapipe" / "hands"
STUDIO_ASSETS = {"studio.js": "application/javascript", "studio.css": "text/css"}
MAX_MESSAGE_BYTES = 64 * 1024
PROTOCOL_VERSION = 1

#: The studio page runs scripts from this server only; MediaPipe needs WebAssembly
#: compilation ('wasm-unsafe-eval', not 'unsafe-eval'), the camera preview a media stream.
STUDIO_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; "
              "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; "
              "media-src 'self' blob: mediastream:; frame-src 'self'; worker-src 'self' blob:; "
              "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
STUDIO_HEADERS = {"Content-Security-Policy": STUDIO_CSP, "X-Content-Type-Options": "nosniff",
                  "Referrer-Policy": "same-origin", "Cache-Control": "no-store"}
# viser's client is one page of inline scripts: it may only be framed by our own pages.
VISER_HEADERS = {"Content-Security-Policy": "frame-ancestors 'self'",
                 "X-Frame-Options": "SAMEORIGIN", "Cache-Control": "no-cache"}

Demonstrator = Annotated[Principal, Depends(require("demonstrator"))]
Researcher = Annotated[Principal, Depends(require("researcher"))]


# ====================================================================== lifespan hooks
def start_studio(app: FastAPI) -> None:
    """Start the embedded viser server and the session registry (FastAPI lifespan)."""
    from backend.studio.server import StudioServer

    settings: Settings = app.state.settings
    studio = StudioServer(app.state.store, viser_port=settings.viser_port,
                          max_sessions=settings.max_studio_sessions,
                          idle_timeout_s=settings.studio_idle_timeout_s)
    studio.start(reap_period_s=settings.studio_reap_period_s)
    app.state.studio = studio


def stop_studio(app: FastAPI) -> None:
    studio = getattr(app.state, "studio", None)
    if studio is not None:
        studio.stop()
        app.state.studio = None


def _studio(app: Any) -> Any:
    studio = getattr(app.state, "studio", None)
    if studio is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the studio is not running")
    return studio


# ====================================================================== schemas
InputSource = Literal["webcam", "stream", "teleop"]
TaskName = Literal["relocate", "door", "hammer", "pen"]
ControlModeName = Literal["position", "velocity"]


class SessionCreate(BaseModel):
    """A new studio session (each browser page gets its own)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"task": "relocate", "demonstrator": "alice", "input_source": "webcam",
         "pso_enabled": True, "seed": 3}]})

    task: TaskName = "relocate"
    demonstrator: str = Field("anonymous", min_length=1, max_length=128,
                              description="stored with every demo; selects the calibration")
    input_source: InputSource = "webcam"
    control_mode: ControlModeName = "position"
    pso_enabled: bool = False
    pso: dict[str, Any] = Field(default_factory=dict,
                                description="PSOConfig overrides, e.g. n_particles, iterations")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed of the initial-state draw")
    max_record_steps: int = Field(0, ge=0, le=20_000,
                                  description="a recording stops itself after this many steps "
                                              "(0: the task's horizon)")


class SessionUpdate(BaseModel):
    """Settings to change (omitted fields keep their value); refused while recording."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"input_source": "teleop"}, {"pso_enabled": True, "pso": {"n_particles": 16}}]})

    task: TaskName | None = None
    demonstrator: str | None = Field(None, min_length=1, max_length=128)
    input_source: InputSource | None = None
    control_mode: ControlModeName | None = None
    pso_enabled: bool | None = None
    pso: dict[str, Any] | None = None
    max_record_steps: int | None = Field(None, ge=0, le=20_000)


class SessionPublic(BaseModel):
    """A session's settings and live status."""

    id: str
    mode: Literal["live", "playback", "watch"]
    settings: dict[str, Any]
    step: int = Field(description="control steps since the last reset")
    goal: bool
    goal_steps: int
    success: bool
    palm_object_m: float = Field(description="hand–object distance, metres")
    pso_active: bool
    control_rate_hz: float
    keypoint_rate_hz: float
    frames_accepted: int
    frames_superseded: int = Field(description="frames replaced by a newer one before a tick used them")
    frames_rejected: int
    recording: dict[str, Any]
    viewers: int = Field(description="viser clients showing this session")
    sockets: int = Field(description="keypoint sockets connected")
    last_error: str | None = Field(description="last failure of the control loop, if any")
    live_error: str | None = Field(description="why live input is unavailable for this task")
    playback: dict[str, Any] | None
    watch: dict[str, Any] | None
    viser_url: str = Field(description="page of viser's client for this session (relative)")
    keypoint_ws: str = Field(description="keypoint WebSocket path of this session")


class ResetRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: int | None = Field(None, ge=0, le=2**63 - 2, description="default: the session's seed + 1")


class ResetResult(BaseModel):
    seed: int
    init_state: dict[str, list[float]] = Field(description="DAPG init_state_dict")


class RecordingStatus(BaseModel):
    state: Literal["idle", "recording", "stopped"]
    steps: int
    goal_steps: int
    max_steps: int
    pso_steps: int
    dropped_steps: int | None = None


class SaveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    tags: list[str] = Field(default_factory=list, max_length=32)
    notes: str = Field("", max_length=10_000)


class SaveResult(BaseModel):
    demo_id: int = Field(description="id of the stored demo (GET /api/demos/{id})")
    steps: int


class TeleopRequest(BaseModel):
    """Teleoperation input (the viser wrist gizmo sets the same)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"position": [0.0, -0.2, 0.15], "grasp": 0.8}]})

    position: tuple[float, float, float] | None = Field(None, description="wrist, world metres")
    wxyz: tuple[float, float, float, float] | None = Field(None, description="wrist orientation")
    grasp: float | None = Field(None, ge=0.0, le=1.0, description="0 open … 1 closed")


class PlaybackRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    demo_id: int = Field(..., ge=1, le=SQLITE_INT_MAX)


class SeekRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    step: int = Field(..., ge=0, le=SQLITE_INT_MAX)


class PlayRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    playing: bool


class WatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run_id: int = Field(..., ge=1, le=SQLITE_INT_MAX)
    which: Literal["final", "best", "latest"] = "final"
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class RewardFieldRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run_id: int | None = Field(None, ge=1, le=SQLITE_INT_MAX,
                               description="null hides the field")


# ====================================================================== helpers
def _session(request: Request, session_id: str, principal: Principal) -> Any:
    from backend.studio.server import SessionNotFound

    try:
        session = _studio(request.app).sessions.get(session_id)
    except SessionNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    if not _owns(principal, session):
        # Not "forbidden": another principal's session does not exist for this caller.
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"studio session {session_id!r} does not exist (closed or expired)")
    return session


def _owns(principal: Principal, session: Any) -> bool:
    return principal.role == "admin" or getattr(session, "owner", None) == principal.name


def _public(session: Any, request: Request) -> SessionPublic:
    return SessionPublic(**session.status(), viser_url=viser_page_url(request, session.id),
                         keypoint_ws=f"/ws/studio/{session.id}")


def viser_page_url(request: Request, session_id: str) -> str:
    """viser's client page for a session, its socket pointed at our relay (same host)."""
    scheme = "wss" if request.url.scheme == "https" else "ws"
    host = request.headers.get("host", f"{request.url.hostname}:{request.url.port}")
    socket = quote(f"{scheme}://{host}/viser/ws/{session_id}", safe="")
    return f"/viser/?websocket={socket}&hideViserLogo"


def _command(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a session command, turning its errors into clear HTTP errors."""
    from backend.studio.playback import PlaybackError
    from backend.studio.settings import SessionError, SettingsError

    try:
        return fn(*args, **kwargs)
    except (PlaybackError, SettingsError) as exc:  # a bad value: the caller must change it
        raise HTTPException(422, str(exc)) from exc
    except SessionError as exc:  # the session's state does not allow it now
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


# ====================================================================== pages and assets
@router.get("/studio", response_class=HTMLResponse, include_in_schema=False)
def studio_page(request: Request) -> Response:
    from backend.api.routes.access import page_principal

    if page_principal(request, "demonstrator") is None:
        return RedirectResponse("/login?next=/studio", status_code=status.HTTP_303_SEE_OTHER)
    return FileResponse(FRONTEND / "index.html", media_type="text/html", headers=STUDIO_HEADERS)


@router.get("/studio/{asset}", include_in_schema=False)
def studio_asset(asset: str) -> Response:
    # An allow-list, not a path: nothing outside these files can be named.
    if asset not in STUDIO_ASSETS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no studio asset {asset!r}")
    return FileResponse(FRONTEND / asset, media_type=STUDIO_ASSETS[asset],
                        headers={"Cache-Control": "no-cache"})


def _viser_build() -> Path:
    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


@router.get("/viser", include_in_schema=False)
def viser_root() -> Response:
    return RedirectResponse("/viser/", status_code=status.HTTP_308_PERMANENT_REDIRECT)


@router.get("/viser/", include_in_schema=False)
def viser_client(_: Demonstrator) -> Response:
    """The installed viser's single-file client (its version matches the server's)."""
    return FileResponse(_viser_build() / "index.html", media_type="text/html",
                        headers=VISER_HEADERS)


_MEDIAPIPE_TYPES = {".js": "application/javascript", ".wasm": "application/wasm",
                    ".data": "application/octet-stream", ".tflite": "application/octet-stream",
                    ".binarypb": "application/octet-stream"}


def mediapipe_files() -> dict[str, Path]:
    """The files of @mediapipe/hands we serve (an allow-list built from the package)."""
    if not MEDIAPIPE.is_dir():
        return {}
    return {p.name: p for p in MEDIAPIPE.iterdir()
            if p.is_file() and p.suffix in _MEDIAPIPE_TYPES}


@router.get("/static/mediapipe/{filename}", include_in_schema=False)
def mediapipe_asset(filename: str) -> Response:
    files = mediapipe_files()
    if not files:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            "MediaPipe Hands is not installed: run `npm ci` in frontend/ "
                            "(make run does it)")
    path = files.get(filename)
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no MediaPipe file {filename!r}")
    # The files are versioned by the npm package; let the browser keep them for a day.
    return FileResponse(path, media_type=_MEDIAPIPE_TYPES[path.suffix],
                        headers={"Cache-Control": "public, max-age=86400"})


# ====================================================================== REST
@router.post("/api/studio/sessions", response_model=SessionPublic, status_code=201,
             operation_id="create_studio_session", summary="Create a studio session",
             responses={429: {"description": "the concurrent-session cap is reached"}})
def create_session(body: SessionCreate, request: Request, principal: Demonstrator
                   ) -> SessionPublic:
    """A new session with its own simulation, retargeter and recorder. Open
    `viser_url` (with `&websocket=` set to this server's `/viser/ws/{id}`) to see it and
    stream keypoints to `keypoint_ws`. Sessions without any client for
    `DEXSTUDIO_STUDIO_IDLE_TIMEOUT_S` (default 30 s) are closed."""
    from backend.studio.server import SessionLimitError
    from backend.studio.settings import SessionError, SessionSettings

    settings = SessionSettings(**body.model_dump())
    try:
        session = _studio(request.app).sessions.create(settings, owner=principal.name)
    except SessionLimitError as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc)) from exc
    except SessionError as exc:
        raise HTTPException(422, str(exc)) from exc
    return _public(session, request)


@router.get("/api/studio/sessions", response_model=list[SessionPublic],
            operation_id="list_studio_sessions", summary="List your studio sessions")
def list_sessions(request: Request, principal: Demonstrator) -> list[SessionPublic]:
    sessions = _studio(request.app).sessions.list()
    return [_public(s, request) for s in sessions if _owns(principal, s)]


@router.get("/api/studio/sessions/{session_id}", response_model=SessionPublic,
            operation_id="get_studio_session", summary="A session's settings and status")
def get_session(session_id: str, request: Request, principal: Demonstrator) -> SessionPublic:
    return _public(_session(request, session_id, principal), request)


@router.patch("/api/studio/sessions/{session_id}", response_model=SessionPublic,
              operation_id="update_studio_session", summary="Change a session's settings")
def update_session(session_id: str, body: SessionUpdate, request: Request,
                   principal: Demonstrator) -> SessionPublic:
    """Task, control mode and PSO changes rebuild the simulation (a fresh seeded reset)."""
    session = _session(request, session_id, principal)
    changes = body.model_dump(exclude_none=True)
    _command(session.configure, **changes)
    return _public(session, request)


@router.delete("/api/studio/sessions/{session_id}", status_code=204,
               operation_id="close_studio_session", summary="Close a session")
def close_session(session_id: str, request: Request, principal: Demonstrator) -> Response:
    """Stops the session; an unsaved episode is dropped (stored demos are untouched)."""
    session = _session(request, session_id, principal)
    _studio(request.app).sessions.close(session.id)
    return Response(status_code=204)


@router.post("/api/studio/sessions/{session_id}/reset", response_model=ResetResult,
             operation_id="reset_studio_session", summary="New seeded initial state")
def reset_session(session_id: str, body: ResetRequest, request: Request,
                  principal: Demonstrator) -> ResetResult:
    session = _session(request, session_id, principal)
    return ResetResult(**_command(session.reset, body.seed))


@router.post("/api/studio/sessions/{session_id}/recording/start", response_model=RecordingStatus,
             operation_id="start_studio_recording", summary="Start recording")
def start_recording(session_id: str, request: Request, principal: Demonstrator) -> RecordingStatus:
    """The episode starts from the simulation's current state (its init_state)."""
    return RecordingStatus(**_command(_session(request, session_id, principal).record_start))


@router.post("/api/studio/sessions/{session_id}/recording/stop", response_model=RecordingStatus,
             operation_id="stop_studio_recording", summary="Stop recording (keep for save)")
def stop_recording(session_id: str, request: Request, principal: Demonstrator) -> RecordingStatus:
    return RecordingStatus(**_command(_session(request, session_id, principal).record_stop))


@router.post("/api/studio/sessions/{session_id}/recording/save", response_model=SaveResult,
             operation_id="save_studio_recording", summary="Save the episode as a demo")
def save_recording(session_id: str, body: SaveRequest, request: Request,
                   principal: Demonstrator) -> SaveResult:
    """Stops a running recording and stores the episode atomically with all its metadata;
    it appears in GET /api/demos at once."""
    session = _session(request, session_id, principal)
    return SaveResult(**_command(session.record_save, tags=body.tags, notes=body.notes))


@router.post("/api/studio/sessions/{session_id}/recording/discard",
             response_model=RecordingStatus, operation_id="discard_studio_recording",
             summary="Discard the episode")
def discard_recording(session_id: str, request: Request, principal: Demonstrator
                      ) -> RecordingStatus:
    return RecordingStatus(**_command(_session(request, session_id, principal).record_discard))


@router.post("/api/studio/sessions/{session_id}/teleop", response_model=SessionPublic,
             operation_id="studio_teleop", summary="Teleoperation input")
def teleop(session_id: str, body: TeleopRequest, request: Request,
           principal: Demonstrator) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.set_teleop, position=body.position, wxyz=body.wxyz, grasp=body.grasp)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/playback", response_model=SessionPublic,
             operation_id="studio_play_demo", summary="Replay a stored demo in the scene")
def play_demo(session_id: str, body: PlaybackRequest, request: Request,
              principal: Demonstrator) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.play_demo, body.demo_id)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/playback/seek", response_model=SessionPublic,
             operation_id="studio_seek", summary="Scrub the replayed demo to a step")
def seek(session_id: str, body: SeekRequest, request: Request,
         principal: Demonstrator) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.seek, body.step)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/playback/play", response_model=SessionPublic,
             operation_id="studio_play", summary="Play or pause a replay or a watched run")
def play(session_id: str, body: PlayRequest, request: Request,
         principal: Demonstrator) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.set_playing, body.playing)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/watch", response_model=SessionPublic,
             operation_id="studio_watch_run", summary="Watch a run's policy act in the scene")
def watch_run(session_id: str, body: WatchRequest, request: Request,
              principal: Researcher) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.watch_run, body.run_id, body.which, body.seed)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/live", response_model=SessionPublic,
             operation_id="studio_go_live", summary="Back to live demonstration")
def go_live(session_id: str, request: Request, principal: Demonstrator) -> SessionPublic:
    session = _session(request, session_id, principal)
    _command(session.go_live)
    return _public(session, request)


@router.post("/api/studio/sessions/{session_id}/reward-field",
             operation_id="studio_reward_field", summary="Show a run's learned reward in 3D")
def reward_field(session_id: str, body: RewardFieldRequest, request: Request,
                 principal: Researcher) -> dict[str, Any]:
    """Coloured points around the target: the run's learned reward (AIRL) for the object at
    each point, the rest of the state from the scene's current state."""
    session = _session(request, session_id, principal)
    return _command(session.show_reward_field, body.run_id)


# ====================================================================== viser relay
@router.websocket("/viser/ws/{session_id}")
async def viser_relay(websocket: WebSocket, session_id: str) -> None:
    """Relay between a browser's viser client and the embedded viser server (127.0.0.1)."""
    import websockets.asyncio.client
    import websockets.exceptions

    principal = await websocket_principal(websocket, "demonstrator")
    if principal is None:
        return
    studio = getattr(websocket.app.state, "studio", None)
    session = studio.sessions.find(session_id) if studio is not None else None
    if session is None or not _owns(principal, session):
        # Accept, then close with a reason: a tracker sees why instead of a bare HTTP 403.
        await websocket.accept()
        await websocket.close(code=4404, reason="no such studio session (closed or expired)")
        return
    offered = websocket.scope.get("subprotocols") or []
    protocol = next((p for p in offered if p.startswith("viser-v")), None)
    await websocket.accept(subprotocol=protocol)
    try:
        upstream = await websockets.asyncio.client.connect(
            studio.upstream_url(session_id), subprotocols=[protocol] if protocol else None,
            max_size=None, compression=None, open_timeout=10, ping_interval=None)
    except (OSError, websockets.exceptions.WebSocketException) as exc:
        log.warning("viser relay for session %s could not reach viser: %s", session_id, exc)
        await websocket.close(code=1011, reason="scene server unavailable")
        return

    async def downstream() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

    async def upstream_pump() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])

    tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_pump())]
    try:
        done, _pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if exc is not None and not isinstance(
                    exc, WebSocketDisconnect | websockets.exceptions.ConnectionClosed | RuntimeError):
                log.warning("viser relay for session %s ended: %r", session_id, exc)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # browser side gone already
            await websocket.close()


# ====================================================================== keypoint socket
class TokenBucket:
    """Rate limit: `rate` messages per second with bursts of a quarter second's worth."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self.capacity = max(2.0, rate * 0.25)
        self.tokens = self.capacity
        self.last = time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.capacity, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def _session_bucket(session: Any, rate: float) -> TokenBucket:
    # One bucket per session, shared by all its sockets (opening more sockets does not buy
    # more messages); every socket handler runs on the server's one event loop.
    bucket = getattr(session, "keypoint_bucket", None)
    if bucket is None or bucket.rate != rate:
        bucket = TokenBucket(rate)
        session.keypoint_bucket = bucket
    return bucket


def _error(code: str, message: str, seq: Any = None) -> dict[str, Any]:
    return {"type": "error", "code": code, "message": message, "seq": seq}


def parse_keypoint_message(obj: dict[str, Any]) -> tuple[K.KeypointFrame, int | None]:
    """A keypoint message → (validated frame, seq); KeypointError names what is wrong."""
    seq = obj.get("seq")
    if seq is not None and (not isinstance(seq, int) or isinstance(seq, bool)):
        raise K.KeypointError(f"seq must be an integer, got {seq!r}")
    body = {k: v for k, v in obj.items() if k not in ("type", "seq")}
    t = body.get("t")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(float(t)):
        raise K.KeypointError(f"t must be a finite number of seconds, got {t!r}")
    return K.KeypointFrame.from_json(body), seq


@router.websocket("/ws/studio/{session_id}")
async def keypoint_socket(websocket: WebSocket, session_id: str) -> None:
    """Keypoint frames in, state and error replies out (see the module docstring)."""
    principal = await websocket_principal(websocket, "demonstrator")
    if principal is None:
        return
    studio = getattr(websocket.app.state, "studio", None)
    session = studio.sessions.find(session_id) if studio is not None else None
    if session is None or not _owns(principal, session):
        # Accept, then close with a reason: a tracker sees why instead of a bare HTTP 403.
        await websocket.accept()
        await websocket.close(code=4404, reason="no such studio session (closed or expired)")
        return
    settings: Settings = websocket.app.state.settings
    await websocket.accept()
    loop = asyncio.get_running_loop()
    outbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=512)

    def enqueue(message: dict[str, Any]) -> None:
        if outbox.full():  # a client that does not read: drop its oldest replies
            with contextlib.suppress(asyncio.QueueEmpty):
                outbox.get_nowait()
        outbox.put_nowait(message)

    def listener(message: dict[str, Any]) -> None:  # called from the control thread
        loop.call_soon_threadsafe(enqueue, message)

    async def sender() -> None:
        while True:
            message = await outbox.get()
            await websocket.send_text(json.dumps(message, allow_nan=False))
            if message["type"] == "closed":  # the session is gone: so is its socket
                await websocket.close(code=4404, reason="studio session closed")
                return

    bucket = _session_bucket(session, settings.keypoint_rate_limit_hz)
    clock = K.TimeChecker()
    limited = 0
    last_limit_reply = 0.0
    last_mode_reply = 0.0
    session.add_listener(listener)
    session.socket_opened()
    send_task = asyncio.create_task(sender())
    enqueue({"type": "welcome", "protocol": PROTOCOL_VERSION, "session": session.id,
             "task": session.settings.task, "input_source": session.settings.input_source,
             "control_rate_hz": session.settings.control_rate_hz,
             "rate_limit_hz": settings.keypoint_rate_limit_hz,
             "max_message_bytes": MAX_MESSAGE_BYTES, "units": "metres",
             "landmarks": list(K.LANDMARK_NAMES)})
    try:
        while True:
            raw = await websocket.receive()
            if raw["type"] == "websocket.disconnect":
                break
            text = raw.get("text")
            if text is None:
                enqueue(_error("bad_message", "send JSON text messages, not binary"))
                continue
            if not bucket.take():
                limited += 1
                now = time.monotonic()
                if now - last_limit_reply > 1.0:  # one reply per second, not one per message
                    last_limit_reply = now
                    enqueue(_error("rate_limited",
                                   f"more than {settings.keypoint_rate_limit_hz:g} messages/s; "
                                   f"{limited} dropped so far"))
                continue
            if len(text) > MAX_MESSAGE_BYTES:
                enqueue(_error("too_large", f"message of {len(text)} bytes exceeds "
                                            f"{MAX_MESSAGE_BYTES}"))
                continue
            try:
                obj = json.loads(text, parse_constant=_reject_constant)
            except ValueError as exc:
                enqueue(_error("bad_json", f"not valid JSON: {exc}"))
                continue
            if not isinstance(obj, dict):
                enqueue(_error("bad_message", "a message must be a JSON object"))
                continue
            kind = obj.get("type", "keypoints" if "keypoints" in obj else None)
            seq = obj.get("seq")
            if kind == "keypoints":
                try:
                    frame, seq = parse_keypoint_message(obj)
                    clock.check(frame.t)
                except K.KeypointError as exc:
                    session.frames_rejected += 1
                    enqueue(_error("bad_keypoints", str(exc), seq))
                    continue
                clock.accept(frame.t)
                if session.live_error is not None:
                    now = time.monotonic()
                    if now - last_mode_reply > 1.0:
                        last_mode_reply = now
                        enqueue(_error("not_supported", session.live_error, seq))
                    continue
                if session.mode != "live" or session.settings.input_source == "teleop":
                    now = time.monotonic()
                    if now - last_mode_reply > 1.0:
                        last_mode_reply = now
                        enqueue(_error("not_live", f"frames are ignored while the session is "
                                                   f"in {session.mode} mode with input "
                                                   f"{session.settings.input_source}", seq))
                    continue
                session.submit_frame(frame, seq)
            elif kind == "hello":
                source = obj.get("source")
                if source is not None and source != session.settings.input_source:
                    if source not in ("stream", "webcam"):
                        enqueue(_error("bad_message", f"source must be stream or webcam, "
                                                      f"got {source!r}"))
                        continue
                    try:
                        await asyncio.to_thread(session.configure, input_source=source)
                    except Exception as exc:  # any refusal is reported to the client
                        enqueue(_error("bad_message", str(exc)))
                        continue
                enqueue({"type": "hello", "input_source": session.settings.input_source})
            elif kind == "ping":
                enqueue({"type": "pong", "t0": obj.get("t0"), "server_time": time.time()})
            elif kind == "status":
                enqueue({"type": "status", **session.status()})
            else:
                enqueue(_error("unknown_type", f"unknown message type {kind!r}; expected "
                                               "keypoints, hello, ping or status", seq))
    except (WebSocketDisconnect, RuntimeError):
        # The tracker went away (the session and any recording carry on), or the session
        # was closed and the sender closed the socket (receive() then refuses).
        pass
    finally:
        session.remove_listener(listener)
        session.socket_closed()
        send_task.cancel()
        try:
            await send_task
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # the socket is gone; nothing to report to
            log.debug("keypoint socket of session %s: sender ended with %r", session_id, exc)


def _reject_constant(name: str) -> Any:
    # json.loads accepts NaN/Infinity by default; the protocol is strict JSON.
    raise ValueError(f"{name} is not valid JSON (keypoints must be finite numbers)")
