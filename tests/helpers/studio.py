"""Driving a studio session like an external tracker: keypoint frames over its WebSocket."""

from __future__ import annotations

import json
import threading
import time


def stream_keypoints(url: str, token: str, session_id: str, frames: list[dict],
                     stop: threading.Event | None = None) -> list[dict]:
    """Send `frames` (KeypointFrame JSON) at ~100 Hz over the session's keypoint socket of
    the server at `url`; returns the state replies up to the one for the last frame (or, when
    `stop` is set before the frames run out, none: the stream just ends there)."""
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://") + f"/ws/studio/{session_id}"
    states = []
    with connect(ws_url, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "welcome"
        ws.send(json.dumps({"type": "hello", "source": "stream"}))
        for i, frame in enumerate(frames):
            if stop is not None and stop.is_set():
                return states
            ws.send(json.dumps({"type": "keypoints", "seq": i, **frame}))
            time.sleep(0.01)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            message = json.loads(ws.recv(timeout=60))
            if message["type"] == "state":
                states.append(message)
                if message["seq"] == len(frames) - 1:
                    break
            elif message["type"] == "error":
                raise AssertionError(f"error reply: {message}")
    return states
