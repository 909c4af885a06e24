"""The studio's REST API: create/list/close sessions, settings, reset, recording,
teleoperation, demo playback, watching a run, the learned-reward field
(`/api/studio/sessions…`), and the lifespan hooks that start the embedded viser server.

The page and its assets are `studio_assets.py`; the viser relay and the keypoint WebSocket
are `studio_sockets.py`; the request/response models are in `backend.api.schemas`.

Every route needs a token (demonstrator role; watching runs and reward fields: researcher),
and a session is only visible to the principal that created it (or an admin).
"""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import quote

from fastapi import Depends, FastAPI, HTTPException, Request, status
from fastapi.responses import Response

from backend.api.auth import Principal, require
from backend.api.schemas import (
    CalibrateRequest,
    CalibrationResult,
    PlaybackRequest,
    PlayRequest,
    RecordingStatus,
    ResetRequest,
    ResetResult,
    RewardFieldRequest,
    SaveRequest,
    SaveResult,
    SeekRequest,
    SessionCreate,
    SessionPublic,
    SessionUpdate,
    TeleopRequest,
    WatchRequest,
)
from backend.api.strict import strict_router
from backend.core.config import Settings

router = strict_router(tags=["studio"])

Demonstrator = Annotated[Principal, Depends(require("demonstrator"))]
Researcher = Annotated[Principal, Depends(require("researcher"))]


# ====================================================================== lifespan hooks
def start_studio(app: FastAPI) -> None:
    """Start the embedded viser server and the session registry (FastAPI lifespan)."""
    from backend.studio.server import StudioServer

    settings: Settings = app.state.settings
    studio = StudioServer(app.state.store, viser_port=settings.viser_port,
                          max_sessions=settings.max_studio_sessions,
                          max_sessions_per_owner=settings.max_studio_sessions_per_token,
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


# ====================================================================== helpers
def _session(request: Request, session_id: str, principal: Principal) -> Any:
    from backend.studio.server import SessionNotFound

    try:
        session = _studio(request.app).sessions.get(session_id)
    except SessionNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    if not owns(principal, session):
        # Not "forbidden": another principal's session does not exist for this caller.
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"studio session {session_id!r} does not exist (closed or expired)")
    return session


def owns(principal: Principal, session: Any) -> bool:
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

    try:
        settings = SessionSettings(**body.model_dump())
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
    return [_public(s, request) for s in sessions if owns(principal, s)]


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


@router.post("/api/studio/sessions/{session_id}/calibrate", response_model=CalibrationResult,
             operation_id="calibrate_studio_hand", summary="Measure and store the hand's size",
             responses={409: {"description": "too few tracked frames, or the hand moved"}})
def calibrate_hand(session_id: str, body: CalibrateRequest, request: Request,
                   principal: Demonstrator) -> CalibrationResult:
    """Per-demonstrator calibration from the tracked frames of the last `seconds`: the
    demonstrator holds their open hand still in view; its palm size and finger lengths give
    the scale factors onto the robot hand, stored for the session's demonstrator and used from
    the next frame on (and by their later sessions and `dexstudio retarget`)."""
    session = _session(request, session_id, principal)
    return CalibrationResult(**_command(session.calibrate, body.seconds))
