"""Studio routes through the real app: sessions, keypoint socket error replies, relay mapping.

The app's lifespan starts the embedded viser server on 127.0.0.1 (port chosen by the OS).
"""

from __future__ import annotations

import contextlib
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.app import create_app
from backend.core.config import Settings
from backend.retarget.synthetic import SyntheticDemonstrator
from backend.sim import tasks
from backend.studio import headless


def _client(tmp_path, **overrides) -> TestClient:
    settings = Settings(db=tmp_path / "studio.sqlite", auth=False, workers=0, **overrides)
    return TestClient(create_app(settings))


def _frames(init_state: dict, steps: int) -> list[dict]:
    demo = SyntheticDemonstrator(tasks.load("relocate"), seed=4)
    state = {k: np.asarray(v) for k, v in init_state.items()}
    return [f.to_json() for f in demo.episode(state, steps=steps, seed=4)]


def _receive_until(ws, kind: str, limit: int = 200) -> dict:
    for _ in range(limit):
        message = ws.receive_json()
        if message["type"] == kind:
            return message
    raise AssertionError(f"no {kind!r} message")


def test_bad_keypoint_messages_get_errors_and_the_session_continues(tmp_path):
    with _client(tmp_path) as client:
        session = client.post("/api/studio/sessions", json={"input_source": "stream"}).json()
        sid = session["id"]
        init = client.post(f"/api/studio/sessions/{sid}/reset", json={"seed": 2}).json()
        frames = _frames(init["init_state"], 30)
        with client.websocket_connect(f"/ws/studio/{sid}") as ws:
            welcome = ws.receive_json()
            assert welcome["type"] == "welcome" and welcome["session"] == sid
            assert client.post(f"/api/studio/sessions/{sid}/recording/start").json()["state"] == "recording"
            for i, frame in enumerate(frames[:10]):
                ws.send_text(json.dumps({"type": "keypoints", "seq": i, **frame}))
            _receive_until(ws, "state")
            nan = [list(p) for p in frames[10]["keypoints"]]
            nan[8][0] = "nan"  # a tracker sending a string NaN
            bad = {
                "not json {": "bad_json",
                json.dumps({"type": "keypoints", "seq": 100, "t": 50.0,
                            "keypoints": nan}): "bad_keypoints",
                '{"type": "keypoints", "seq": 101, "t": 50.0, "keypoints": [[NaN, 0, 0]]}': "bad_json",
                json.dumps({"type": "keypoints", "seq": 102, "t": 50.0,
                            "keypoints": frames[10]["keypoints"][:20]}): "bad_keypoints",
                json.dumps({"type": "keypoints", "seq": 103, "t": 50.0,
                            "keypoints": (np.asarray(frames[10]["keypoints"]) * 1000).tolist()}): "bad_keypoints",
                json.dumps({"type": "keypoints", "seq": 104, "t": 0.0,
                            "keypoints": frames[10]["keypoints"]}): "bad_keypoints",  # time went back
                json.dumps({"type": "keypoints", "seq": 105, "t": "soon",
                            "keypoints": frames[10]["keypoints"]}): "bad_keypoints",
                json.dumps({"type": "teleport", "seq": 106}): "unknown_type",
                json.dumps([1, 2, 3]): "bad_message",
                "x" * 70_000: "too_large",
            }
            for text, code in bad.items():
                ws.send_text(text)
                reply = _receive_until(ws, "error")
                assert reply["code"] == code, (text[:80], reply)
            ws.send_bytes(b"\x00\x01")
            assert _receive_until(ws, "error")["code"] == "bad_message"
            for i, frame in enumerate(frames[10:], start=10):
                ws.send_text(json.dumps({"type": "keypoints", "seq": i, **frame}))
            last = None
            while last is None or last["seq"] < 29:
                last = _receive_until(ws, "state")
            assert last["recording"] and last["recorded_steps"] > 0
            ws.send_text(json.dumps({"type": "ping", "t0": 1.5}))
            assert _receive_until(ws, "pong")["t0"] == 1.5
        status = client.get(f"/api/studio/sessions/{sid}").json()
        assert status["recording"]["state"] == "recording"
        # Sent faster than the control rate: every valid frame was used or superseded.
        assert status["frames_accepted"] + status["frames_superseded"] == 30
        assert status["frames_rejected"] == 5
        assert status["last_error"] is None
        saved = client.post(f"/api/studio/sessions/{sid}/recording/save", json={}).json()
        demo = client.get(f"/api/demos/{saved['demo_id']}").json()
        assert (demo["task"], demo["source"], demo["length"]) == ("relocate", "stream", saved["steps"])


def test_closing_a_session_closes_its_sockets(tmp_path):
    with _client(tmp_path) as client:
        sid = client.post("/api/studio/sessions", json={}).json()["id"]
        with client.websocket_connect(f"/ws/studio/{sid}") as ws:
            ws.receive_json()
            assert client.delete(f"/api/studio/sessions/{sid}").status_code == 204
            assert _receive_until(ws, "closed")["type"] == "closed"
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
            assert closed.value.code == 4404


def test_rate_limit_and_session_cap(tmp_path):
    with _client(tmp_path, keypoint_rate_limit_hz=20.0, max_studio_sessions=1) as client:
        sid = client.post("/api/studio/sessions", json={"input_source": "stream"}).json()["id"]
        full = client.post("/api/studio/sessions", json={})
        assert full.status_code == 429 and "sessions are in use" in full.json()["detail"]
        with client.websocket_connect(f"/ws/studio/{sid}") as ws:
            ws.receive_json()
            for _ in range(30):
                ws.send_text(json.dumps({"type": "ping"}))
            reply = _receive_until(ws, "error")
            assert reply["code"] == "rate_limited"
        assert client.delete(f"/api/studio/sessions/{sid}").status_code == 204
        assert client.get(f"/api/studio/sessions/{sid}").status_code == 404
        assert client.post("/api/studio/sessions", json={}).status_code == 201


@contextlib.contextmanager
def _live_server(tmp_path):
    """The app under a real uvicorn in a thread (the relay needs a real event loop: the
    TestClient cancels websocket handlers that are still closing their upstream)."""
    import socket
    import threading

    import uvicorn

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    app = create_app(Settings(db=tmp_path / "live.sqlite", auth=False, workers=0))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield app, f"127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_relay_maps_the_viser_client_to_its_session(tmp_path):
    import asyncio

    import httpx
    import websockets

    with _live_server(tmp_path) as (app, host):
        sid = httpx.post(f"http://{host}/api/studio/sessions", json={}).json()["id"]
        session = app.state.studio.sessions.get(sid)

        async def view() -> set[str]:
            scene = headless.SceneState()
            async with websockets.connect(f"ws://{host}/viser/ws/{sid}", max_size=None,
                                          subprotocols=[headless.subprotocol()]) as ws:
                await ws.send(headless.camera_message())
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline and "/studio/bodies/palm" not in scene.nodes:
                    scene.apply(headless.decode_batch(await asyncio.wait_for(ws.recv(), 20)))
                assert session.viewer_count == 1
            return {n for n in scene.nodes if n.startswith("/studio/bodies/")}

        assert len(asyncio.run(view())) == 28
        deadline = time.monotonic() + 10
        while session.viewer_count and time.monotonic() < deadline:
            time.sleep(0.05)
        assert session.viewer_count == 0  # the relay closed viser's side too

        async def unknown() -> int:
            try:
                async with websockets.connect(f"ws://{host}/viser/ws/nope",
                                              subprotocols=[headless.subprotocol()]) as ws:
                    await ws.recv()
            except websockets.ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd else -1
            return 0

        assert asyncio.run(unknown()) == 4404


def test_direct_viser_connections_without_the_relay_secret_are_dropped(tmp_path):
    import asyncio

    import websockets

    with _client(tmp_path) as client:
        sid = client.post("/api/studio/sessions", json={}).json()["id"]
        studio = client.app.state.studio
        session = studio.sessions.get(sid)

        async def attempt() -> bool:
            url = f"ws://127.0.0.1:{studio.port}/wrong-secret/{sid}"
            async with websockets.connect(url, subprotocols=[headless.subprotocol()]) as ws:
                await ws.send(headless.camera_message())
                try:
                    while True:
                        await asyncio.wait_for(ws.recv(), 10)
                except websockets.ConnectionClosed as closed:
                    return closed.rcvd is not None and closed.rcvd.code == 4403
            return False

        assert asyncio.run(attempt())
        assert session.viewer_count == 0


def test_static_files_and_auth(tmp_path):
    with _client(tmp_path) as client:
        assert client.get("/static/mediapipe/hands.js").status_code == 200
        assert client.get("/static/mediapipe/package.json").status_code == 404
        assert client.get("/static/mediapipe/..%2F..%2F..%2Fpyproject.toml").status_code == 404
        assert client.get("/studio/studio.js").status_code == 200
        assert client.get("/studio/index.html").status_code == 404
        viser_page = client.get("/viser/")
        assert viser_page.status_code == 200 and "<title>Viser</title>" in viser_page.text
        assert client.get("/studio").status_code == 200
    settings = Settings(db=tmp_path / "auth.sqlite", auth=True, workers=0)
    with TestClient(create_app(settings)) as client:
        assert client.post("/api/studio/sessions", json={}).status_code == 401
        assert client.get("/viser/").status_code == 401
        page = client.get("/studio", follow_redirects=False)
        assert page.status_code == 303 and page.headers["location"].startswith("/login")
        with pytest.raises(WebSocketDisconnect) as refused, \
                client.websocket_connect("/ws/studio/anything") as ws:
            ws.receive_json()
        assert refused.value.code == 1008
