"""Studio speed through a real server: keypoint-in → pose-out latency and sustained control rate.

Starts `dexstudio serve` (127.0.0.1, a free port, no workers) on a temporary database and, per
scenario, creates studio sessions over REST. Each session gets what a demonstrator's browser
would give it: a viser client connected through the app's relay (a headless one, see
`backend.studio.headless`) and a keypoint WebSocket on which the synthetic demonstrator's
relocate keypoints are sent at 100 Hz.

Scenarios: 1 session without PSO, 4 concurrent sessions without PSO, 1 session with PSO
(16 particles × 5 iterations, the thesis's settings).

* control rate: control steps per second of each session over the streaming window (from
  its step counter); with PSO, over the steps on which PSO was active;
* latency: from sending a keypoint frame to the arrival, at the viser client, of the first
  scene batch that carries the palm pose computed from it (or from a later frame). The
  server stamps the `state` reply with the perf_counter time it queued the pose, viser stamps
  each batch with its perf_counter time; both are CLOCK_MONOTONIC on Linux, shared by the
  processes of one machine. `ack` latency (frame → state reply) is reported too.

Scene readiness (issue 24): `scene_ready_s` is the median over `--scene-loads` loads of the
studio page in headless Chromium (software WebGL, `?fixedDpr=0.4`) of the time from the start
of the page load to the hand's bodies in the viser scene tree, as the page records it
(`window.dexStudio.sceneReadyMs`, on the page's own clock from navigation start); measured
quiet and again with an NPG training run going on the server's local worker
(`scene_ready_s_training`). `scene_settled_s` (and `_training`) is the time until the page
answers a call within 100 ms three times in a row: drawing the new scene on software WebGL
keeps the page's main thread busy for a while after the hand appears.

`scene_painted_s` (and `_training`) is measured by pixels instead: screenshots of the viser
view (1280×800, `?fixedDpr=0.5`) from the start of the page load until the table and the hand
are drawn (`drawn`); the screenshot call waits for a busy page as a person's eyes would. A
load that gets nowhere within 120 s counts in `scene_timeouts` and the benchmark still prints
its JSON (`null` for a figure no load reached). `page_fps_tracking`: frames per second the
page paints with the webcam on (Chromium's fake camera) and MediaPipe tracking, with
`track_hz` and the page's `input_latency_ms_p50/p99`. `--only scene` runs just these loads.

Targets (issue 6): ≥ 60 Hz per session without PSO with 4 sessions, ≥ 30 Hz with PSO with 1;
(issue 24) scene ready ≤ 3 s; (the studio in real time) 98 Hz with PSO and with four
sessions, a painted scene ≤ 3 s quiet and ≤ 5 s with a training run.
Last line JSON: {"hz_1_session", "hz_4_sessions", "hz_pso_1_session", "latency_ms_p50",
"latency_ms_p99", "scene_ready_s", "scene_painted_s", "scene_painted_s_training",
"scene_timeouts", ...} (hz_4_sessions is the
slowest of the four sessions; latencies are from the 1-session run without PSO).

    python benchmarks/studio.py [--seconds 12] [--rate 100] [--scene-loads 5] [--only scene]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.core.config import Settings  # noqa: E402
from backend.retarget.synthetic import SyntheticDemonstrator  # noqa: E402
from backend.sim import tasks  # noqa: E402
from backend.studio import headless  # noqa: E402
from tests.helpers.browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402
from tests.helpers.server import Server  # noqa: E402

PALM = "/studio/bodies/palm"


async def drive_session(server: Server, session_id: str,
                        frames: list[dict[str, Any]], rate_hz: float) -> dict[str, Any]:
    """Stream `frames` into one session with a headless viewer attached; raw measurements."""
    import httpx
    import websockets

    def get_status() -> dict[str, Any]:
        # A fresh connection each time: uvicorn drops keep-alive connections idle for 5 s.
        response = httpx.get(f"{server.url}/api/studio/sessions/{session_id}",
                             headers=server.headers, timeout=30)
        response.raise_for_status()
        return response.json()

    host = server.url.removeprefix("http://")
    sent: dict[int, float] = {}
    states: list[tuple[float, dict[str, Any]]] = []
    palm_batches: list[tuple[float, float]] = []  # (server time, received)
    done = asyncio.Event()

    async with websockets.connect(f"ws://{host}/viser/ws/{session_id}", max_size=None,
                                  subprotocols=[headless.subprotocol()],
                                  additional_headers=server.headers) as viewer, \
            websockets.connect(f"ws://{host}/ws/studio/{session_id}",
                               additional_headers=server.headers) as keypoints:
        await viewer.send(headless.camera_message())

        async def read_viewer() -> None:
            while not done.is_set():
                try:
                    payload = await asyncio.wait_for(viewer.recv(), 0.5)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosedOK:
                    return
                received = time.perf_counter()
                batch = headless.decode_batch(payload, received)
                if any(m.get("type") == "SetPositionMessage" and m.get("name") == PALM
                       for m in batch.messages):
                    palm_batches.append((batch.server_time, received))

        async def read_keypoints() -> None:
            while not done.is_set():
                try:
                    text = await asyncio.wait_for(keypoints.recv(), 0.5)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosedOK:
                    return
                message = json.loads(text)
                if message["type"] == "state":
                    states.append((time.perf_counter(), message))
                elif message["type"] == "error":
                    raise RuntimeError(f"session {session_id}: {message}")

        json.loads(await asyncio.wait_for(keypoints.recv(), 10))  # welcome
        readers = [asyncio.create_task(read_viewer()), asyncio.create_task(read_keypoints())]
        # Wait until the viewer is attached (its scene is built) before timing anything.
        for _ in range(200):
            status = await asyncio.to_thread(get_status)
            if status["viewers"] == 1:
                break
            await asyncio.sleep(0.05)
        step0 = status["step"]
        t_start = time.perf_counter()
        for k, frame in enumerate(frames):
            target = t_start + k / rate_hz
            delay = target - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            sent[k] = time.perf_counter()
            await keypoints.send(json.dumps({"type": "keypoints", "seq": k, **frame}))
        t_end = time.perf_counter()
        status = await asyncio.to_thread(get_status)
        step1 = status["step"]
        await asyncio.sleep(0.3)  # the last replies and scene batches
        done.set()
        await asyncio.gather(*readers, return_exceptions=True)
    return {"sent": sent, "states": states, "palm_batches": palm_batches,
            "control_hz": (step1 - step0) / (t_end - t_start), "status": status}


def pose_out_latencies(run: dict[str, Any]) -> tuple[list[float], list[float]]:
    """(pose-out, ack) latencies in ms for every frame that got a state reply."""
    sent, states = run["sent"], sorted(run["states"], key=lambda s: s[1]["seq"])
    batches = sorted(run["palm_batches"])
    batch_times = np.array([b[0] for b in batches])
    pose, ack = [], []
    # The push that carries a frame's pose: its own, or the next frame's that pushed.
    next_push: float | None = None
    for received, message in reversed(states):
        if message["scene_time"] is not None:
            next_push = message["scene_time"]
        ack.append((received - sent[message["seq"]]) * 1e3)
        if next_push is None or not len(batch_times):
            continue
        i = int(np.searchsorted(batch_times, next_push))
        if i < len(batches):
            pose.append((batches[i][1] - sent[message["seq"]]) * 1e3)
    return pose, ack


def pso_control_hz(run: dict[str, Any]) -> tuple[float, int]:
    """Control steps per second while PSO was active: over every pair of consecutive state
    replies that both had PSO active (the held ticks between them ran PSO too);
    (hz, PSO-active replies)."""
    ordered = sorted(run["states"], key=lambda s: s[1]["seq"])
    steps = seconds = 0.0
    active = 0
    for (r0, m0), (r1, m1) in itertools.pairwise(ordered):
        active += int(m0["pso_active"])
        if m0["pso_active"] and m1["pso_active"]:
            steps += m1["step"] - m0["step"]
            seconds += r1 - r0
    return (steps / seconds if seconds > 0 else 0.0), active


def scenario(server: Server, sessions: int, pso: bool, seconds: float, rate_hz: float,
             pso_settings: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    import httpx

    http = httpx.Client(base_url=server.url, headers=server.headers, timeout=30,
                        transport=httpx.HTTPTransport(retries=2))
    task = tasks.load("relocate")
    ids, all_frames = [], []
    for i in range(sessions):
        created = http.post("/api/studio/sessions", json={
            "input_source": "stream", "pso_enabled": pso, "pso": pso_settings or {},
            "demonstrator": f"bench-{i}", "seed": 10 + i})
        created.raise_for_status()
        sid = created.json()["id"]
        reset = http.post(f"/api/studio/sessions/{sid}/reset", json={"seed": 10 + i}).json()
        init = {k: np.asarray(v) for k, v in reset["init_state"].items()}
        demo = SyntheticDemonstrator(task, seed=20 + i)
        all_frames.append([f.to_json() for f in demo.episode(init, steps=int(seconds * rate_hz),
                                                             seed=20 + i)])
        ids.append(sid)

    async def run_all() -> list[dict[str, Any]]:
        return await asyncio.gather(*(drive_session(server, sid, frames, rate_hz)
                                      for sid, frames in zip(ids, all_frames, strict=True)))

    try:
        return asyncio.run(run_all())
    finally:
        for sid in ids:
            http.delete(f"/api/studio/sessions/{sid}")
        http.close()


def _settled_at(page, budget_s: float = 120.0) -> float:
    """The page's clock (s from navigation) once it answers a call within 100 ms three
    times in a row: the scene is drawn and the page reacts to the demonstrator again."""
    deadline = time.monotonic() + budget_s
    quick = 0
    while time.monotonic() < deadline:
        sent = time.monotonic()
        now_ms = page.evaluate("() => performance.now()")
        quick = quick + 1 if time.monotonic() - sent < 0.1 else 0
        if quick == 3:
            return now_ms / 1000.0
        time.sleep(0.05)
    raise TimeoutError(f"the studio page stayed busy for {budget_s:.0f} s")


def drawn(png: bytes) -> bool:
    """Whether a screenshot of the viser view shows the scene: the table top (light, grey:
    all channels 150-235 within 25 of each other) on at least 3 % of the pixels and the hand
    (tan: red > green > blue by 15+, red 120-240) on at least 0.2 %. An empty viser view is
    one dark colour."""
    import io

    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    grey = (np.minimum(np.minimum(r, g), b) >= 150) & (np.maximum(np.maximum(r, g), b) <= 235) \
        & (np.maximum(np.maximum(r, g), b) - np.minimum(np.minimum(r, g), b) <= 25)
    tan = (r >= 120) & (r <= 240) & (r - g >= 15) & (g - b >= 15)
    return bool(grey.mean() >= 0.03 and tan.mean() >= 0.002)


def _painted_at(page, t0: float, budget_s: float) -> float:
    """Seconds from `t0` (time.monotonic() before the page load) until a screenshot of the
    viser view shows the table and the hand (`drawn`): what the demonstrator sees, however
    long the page's own marker says its scene tree took. The screenshot call itself waits
    for the busy page, as a person's eyes would."""
    deadline = t0 + budget_s
    scene = page.locator("#viser")
    while time.monotonic() < deadline:
        try:
            if drawn(scene.screenshot(timeout=max(1000, int((deadline - time.monotonic()) * 1000)))):
                return time.monotonic() - t0
        except Exception as exc:  # Playwright's timeout, or the frame not there yet
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no painted scene within {budget_s:.0f} s ({exc})") from exc
        time.sleep(0.1)
    raise TimeoutError(f"no painted scene within {budget_s:.0f} s")


def scene_ready_times(server: Server, loads: int, budget_s: float = 120.0) -> dict[str, list]:
    """For `loads` fresh studio pages: seconds from page load to the hand in the scene tree
    (`ready`, the page's marker), to the table and hand painted on screen (`painted`, by
    pixels) and to the page being responsive again (`settled`). A load that does not get
    there within `budget_s` is counted in `timeouts` (and its figures are left out), not a
    crash of the benchmark."""
    from playwright.sync_api import sync_playwright

    out: dict[str, list] = {"ready": [], "painted": [], "settled": [], "timeouts": []}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for load in range(loads):
                context = browser.new_context(viewport={"width": 1280, "height": 800})
                page = context.new_page()
                try:
                    page.goto(f"{server.url}/login?token={server.token}&next=/api/me")
                    t0 = time.monotonic()
                    page.goto(f"{server.url}/studio?fixedDpr=0.5", timeout=int(budget_s * 1000))
                    out["painted"].append(_painted_at(page, t0, budget_s))
                    page.wait_for_function(
                        "() => window.dexStudio && window.dexStudio.sceneReadyMs",
                        timeout=int(budget_s * 1000))
                    out["ready"].append(page.evaluate("() => window.dexStudio.sceneReadyMs") / 1000.0)
                    out["settled"].append(_settled_at(page, budget_s))
                except Exception as exc:  # a timed-out load is a result, not a crash
                    out["timeouts"].append(f"load {load + 1}: {type(exc).__name__}: {str(exc)[:200]}")
                finally:
                    context.close()
        finally:
            browser.close()
    return out


def page_while_tracking(server: Server, seconds: float = 10.0,
                        budget_s: float = 180.0) -> dict[str, Any]:
    """The studio page with the webcam on (Chromium's fake camera, its test pattern) and
    MediaPipe Hands tracking: frames the page paints per second and hand-tracking inferences
    per second (the page's own meters, sampled every 0.5 s for `seconds`), and how long the
    page takes to answer a call (input latency: what a click would wait)."""
    from playwright.sync_api import sync_playwright

    args = [*CHROMIUM_ARGS, "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=args)
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 800},
                                          permissions=["camera"])
            page = context.new_page()
            page.goto(f"{server.url}/login?token={server.token}&next=/api/me")
            page.goto(f"{server.url}/studio?fixedDpr=0.5", timeout=int(budget_s * 1000))
            page.wait_for_function("() => window.dexStudio && window.dexStudio.handsReady",
                                   timeout=int(budget_s * 1000))
            page.evaluate("() => document.querySelector('#camera-start').click()")
            page.wait_for_function("() => (window.dexStudio.cameraResults || 0) >= 3",
                                   timeout=int(budget_s * 1000))
            fps, track, latency = [], [], []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                sent = time.monotonic()
                sample = page.evaluate("() => [window.dexStudio.pageFps, window.dexStudio.trackHz]")
                latency.append((time.monotonic() - sent) * 1000.0)
                fps.append(sample[0])
                track.append(sample[1])
                time.sleep(0.5)
            context.close()
        finally:
            browser.close()
    return {"page_fps_tracking": round(float(np.median(fps)), 1),
            "track_hz": round(float(np.median(track)), 1),
            "input_latency_ms_p50": round(_pct(latency, 50), 1),
            "input_latency_ms_p99": round(_pct(latency, 99), 1)}


def scene_ready_while_training(server: Server, loads: int) -> dict[str, list]:
    """scene_ready_times with an NPG run (no demos needed) going on the local worker."""
    with server.client() as client:
        launched = client.post("/api/runs", json={"algo": "npg", "task": "relocate",
                                                  "config": {"iterations": 10_000}})
        launched.raise_for_status()
        run_id = launched.json()["runs"][0]["id"]
        deadline = time.monotonic() + 120
        while client.get(f"/api/runs/{run_id}").json()["iteration"] < 1:  # it is sampling
            if time.monotonic() > deadline:
                raise TimeoutError("the training run did not start")
            time.sleep(0.5)
        try:
            return scene_ready_times(server, loads)
        finally:
            client.post(f"/api/runs/{run_id}/cancel")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _median(values: list[float]) -> float | None:
    """Median rounded to 0.01, or None (JSON null) when every load timed out."""
    return round(float(np.median(values)), 2) if values else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # 12 s: the synthetic demonstrator reaches the ball after a few seconds; the PSO rate is
    # measured over the steps after that (a few hundred at 12 s, a few dozen at 6 s).
    parser.add_argument("--seconds", type=float, default=12.0, help="streaming time per scenario")
    parser.add_argument("--rate", type=float, default=100.0, help="keypoint frames per second")
    parser.add_argument("--scene-loads", type=int, default=5,
                        help="studio page loads per scene-ready measurement")
    parser.add_argument("--only", choices=("all", "scene", "sessions"), default="all",
                        help="run only the scene loads or only the session scenarios")
    args = parser.parse_args()
    if args.scene_loads < 1:
        parser.error(f"--scene-loads must be at least 1, got {args.scene_loads}")

    with tempfile.TemporaryDirectory(prefix="dexstudio-bench-") as tmp:
        # One local worker, at the product's default niceness: idle until the last
        # measurement trains beside the studio.
        nice = Settings.model_fields["worker_nice"].default
        server = Server(Path(tmp) / "bench.sqlite", workers=1,
                        extra_env={"DEXSTUDIO_WORKER_NICE": str(nice)}).wait_ready(timeout=90)
        try:
            if args.only != "scene":
                one = scenario(server, 1, False, args.seconds, args.rate)
                four = scenario(server, 4, False, args.seconds, args.rate)
                pso = scenario(server, 1, True, args.seconds, args.rate)
            if args.only != "sessions":
                quiet = scene_ready_times(server, args.scene_loads)
                training = scene_ready_while_training(server, args.scene_loads)
                try:
                    tracking: dict[str, Any] = page_while_tracking(server)
                except Exception as exc:  # a page that never tracks is a result, not a crash
                    tracking = {"page_fps_tracking": None,
                                "tracking_error": f"{type(exc).__name__}: {str(exc)[:200]}"}
        except BaseException:
            print(server.log_path.read_text()[-4000:], file=sys.stderr)
            raise
        finally:
            server.stop()

    result: dict[str, Any] = {"cpu_count": os.cpu_count()}
    if args.only != "sessions":
        for label, m in (("quiet", quiet), ("with a training run", training)):
            print(f"scene {label}: painted {', '.join(f'{t:.2f}' for t in m['painted'])} s, "
                  f"ready (marker) {', '.join(f'{t:.2f}' for t in m['ready'])} s, settled "
                  f"{', '.join(f'{t:.2f}' for t in m['settled'])} s"
                  + (f"; timed out: {'; '.join(m['timeouts'])}" if m["timeouts"] else ""))
        result.update({
            "scene_ready_s": _median(quiet["ready"]),
            "scene_painted_s": _median(quiet["painted"]),
            "scene_settled_s": _median(quiet["settled"]),
            "scene_ready_s_training": _median(training["ready"]),
            "scene_painted_s_training": _median(training["painted"]),
            "scene_settled_s_training": _median(training["settled"]),
            "scene_loads": args.scene_loads,
            "scene_timeouts": len(quiet["timeouts"]) + len(training["timeouts"]),
            **tracking,
        })
        print(f"tracking with the webcam: {tracking}")
    if args.only == "scene":
        print(json.dumps(result))
        return 0
    pose1, ack1 = pose_out_latencies(one[0])
    pose4 = [x for run in four for x in pose_out_latencies(run)[0]]
    pose_pso, _ = pose_out_latencies(pso[0])
    hz4 = [run["control_hz"] for run in four]
    hz_pso, pso_steps = pso_control_hz(pso[0])
    print(f"1 session : {one[0]['control_hz']:.1f} Hz control, pose-out p50 "
          f"{_pct(pose1, 50):.1f} ms p99 {_pct(pose1, 99):.1f} ms, ack p50 {_pct(ack1, 50):.1f} ms")
    print(f"4 sessions: {', '.join(f'{h:.1f}' for h in hz4)} Hz control, pose-out p50 "
          f"{_pct(pose4, 50):.1f} ms p99 {_pct(pose4, 99):.1f} ms")
    print(f"PSO       : {hz_pso:.1f} Hz over {pso_steps} PSO-active steps "
          f"({pso[0]['control_hz']:.1f} Hz over the whole run), pose-out p50 "
          f"{_pct(pose_pso, 50):.1f} ms p99 {_pct(pose_pso, 99):.1f} ms")
    result.update({
        "hz_1_session": round(one[0]["control_hz"], 1),
        "hz_4_sessions": round(min(hz4), 1),
        "hz_pso_1_session": round(hz_pso, 1),
        "latency_ms_p50": round(_pct(pose1, 50), 2),
        "latency_ms_p99": round(_pct(pose1, 99), 2),
        "hz_4_sessions_mean": round(float(np.mean(hz4)), 1),
        "pso_active_steps": pso_steps,
        "ack_latency_ms_p50": round(_pct(ack1, 50), 2),
        "ack_latency_ms_p99": round(_pct(ack1, 99), 2),
        "latency_4_sessions_ms_p50": round(_pct(pose4, 50), 2),
        "latency_4_sessions_ms_p99": round(_pct(pose4, 99), 2),
        "latency_pso_ms_p50": round(_pct(pose_pso, 50), 2),
        "latency_pso_ms_p99": round(_pct(pose_pso, 99), 2),
        "frames_per_session": int(args.seconds * args.rate), "keypoint_rate_hz": args.rate,
    })
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
