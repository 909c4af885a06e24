"""The studio's two WebSockets: `WS /viser/ws/{session}` relays a browser's viser client to
the embedded viser server on 127.0.0.1 (one URL and one port for the user, and auth covers the
scene too), and `WS /ws/studio/{session}` takes keypoint frames in and sends state/error
replies out (the README's "Keypoint stream protocol").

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
from typing import Any

from fastapi import WebSocket
from starlette.websockets import WebSocketDisconnect

from backend.api.auth import websocket_principal
from backend.api.routes.studio import owns
from backend.api.strict import strict_router
from backend.core.config import Settings
from backend.retarget import keypoints as K

log = logging.getLogger(__name__)

router = strict_router(tags=["studio"])

MAX_MESSAGE_BYTES = 64 * 1024
PROTOCOL_VERSION = 1


# ====================================================================== viser relay
async def _owned_session(websocket: WebSocket, session_id: str) -> Any | None:
    """The caller's live session, or None once the handshake has been refused (no token:
    closed 1008 by websocket_principal; unknown or someone else's session: accepted, then
    closed 4404 with a reason, so a tracker sees why instead of a bare HTTP 403)."""
    principal = await websocket_principal(websocket, "demonstrator")
    if principal is None:
        return None
    studio = getattr(websocket.app.state, "studio", None)
    session = studio.sessions.find(session_id) if studio is not None else None
    if session is None or not owns(principal, session):
        await websocket.accept()
        await websocket.close(code=4404, reason="no such studio session (closed or expired)")
        return None
    return session


@router.websocket("/viser/ws/{session_id}")
async def viser_relay(websocket: WebSocket, session_id: str) -> None:
    """Relay between a browser's viser client and the embedded viser server (127.0.0.1)."""
    import websockets.asyncio.client
    import websockets.exceptions

    session = await _owned_session(websocket, session_id)
    if session is None:
        return
    offered = websocket.scope.get("subprotocols") or []
    protocol = next((p for p in offered if p.startswith("viser-v")), None)
    await websocket.accept(subprotocol=protocol)
    try:
        upstream = await websockets.asyncio.client.connect(
            websocket.app.state.studio.upstream_url(session_id), subprotocols=[protocol] if protocol else None,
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
    session = await _owned_session(websocket, session_id)
    if session is None:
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
