"""The studio in real headless Chromium against a real `dexstudio serve` process.

Every request that does not go to 127.0.0.1 is aborted and recorded: the page must load
viser's client and MediaPipe Hands from our server alone. The scene is checked through
`window.__viserSceneTree` inside the viser iframe (polled with generous timeouts; software
WebGL is slow, frames are never counted). The hand is driven by the synthetic demonstrator's
keypoints over the session's WebSocket, like an external tracker.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest

from tests.helpers.browser import (
    ARTIFACTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    SCREENSHOT_TIMEOUT_MS,
    require_chromium,
    server_with_token,
)
from tests.helpers.studio import stream_keypoints

pytestmark = pytest.mark.browser

# Node names from the scene tree; poses from viser's mutable pose map (updated per message
# without a React render; the tree only holds the creation messages).
BODIES_JS = """() => {
  const tree = window.__viserSceneTree;
  if (!tree) return null;
  const poses = (window.__viserMutable && window.__viserMutable.nodePoseData) || {};
  const out = {};
  for (const name of Object.keys(tree.getState())) {
    if (name.startsWith('/studio/bodies/')) {
      const pose = poses[name];
      out[name] = pose ? Array.from(pose.position) : null;
    }
  }
  return out;
}"""
MEDIAPIPE_FILES = ("hands.js", "hands_solution_packed_assets_loader.js", "hands.binarypb",
                   "hands_solution_packed_assets.data", "hand_landmark_full.tflite")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    require_chromium()
    # One token for every test's pages; a test ends by closing its browser context, which
    # fires no pagehide (a real closed tab does), so its session lives until the reaper's
    # 30 s: the per-token cap is the server-wide one here (tests/test_security_limits.py
    # checks the per-token cap itself).
    srv, srv.demonstrator_token = server_with_token(
        tmp_path_factory.mktemp("studio") / "studio.sqlite", "demonstrator", "browser-demonstrator",
        extra_env={"DEXSTUDIO_MAX_STUDIO_SESSIONS_PER_TOKEN": "8"})
    yield srv
    srv.stop()  # by its own PID (SIGTERM, then SIGKILL of its process group)


class Network:
    """Records every request of a browser context and aborts those not to 127.0.0.1."""

    def __init__(self, context) -> None:
        self.requests: list[str] = []
        self.blocked: list[str] = []
        context.route("**/*", self._route)
        context.on("request", lambda request: self.requests.append(request.url))

    def _route(self, route) -> None:
        url = route.request.url
        if url.startswith(("http://127.0.0.1:", "ws://127.0.0.1:")):
            route.continue_()
        else:
            self.blocked.append(url)
            route.abort()


def _wait_js(page, expression: str, timeout_s: float, what: str) -> None:
    """Poll a JS function until it returns truthy (page.wait_for_function would eval a
    string in the page, which the studio's Content-Security-Policy rightly forbids)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if page.evaluate(expression):
            return
        page.wait_for_timeout(250)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def _shot(page, name: str) -> None:
    """A screenshot of the state the test has just checked, in test-artifacts/."""
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"studio-{name}.png"), timeout=SCREENSHOT_TIMEOUT_MS)


def _viser_frame(page):
    for frame in page.frames:
        if "/viser/" in frame.url:
            return frame
    return None


def _wait_for_bodies(page, count: int, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    bodies: dict = {}
    while time.monotonic() < deadline:
        frame = _viser_frame(page)
        if frame is not None:
            try:
                bodies = frame.evaluate(BODIES_JS) or {}
            except Exception as exc:  # the frame may be navigating; poll again
                bodies = {"error": str(exc)}
            if len([k for k in bodies if k.startswith("/studio/")]) >= count:
                return bodies
        page.wait_for_timeout(500)  # lets Playwright dispatch events while we wait
    raise AssertionError(f"the scene never held {count} bodies; last seen: {list(bodies)[:5]}")


def _open_studio(browser, server, query: str = "?fixedDpr=0.4", init_script: str | None = None):
    # A low render resolution: SwiftShader draws every frame on the CPU the server shares.
    context = browser.new_context(viewport={"width": 1100, "height": 700})
    if init_script:  # runs in the page before its own scripts
        context.add_init_script(init_script)
    network = Network(context)
    page = context.new_page()
    # `next` is encoded: unencoded, every parameter after the first `&` would be the login
    # route's, not the studio's.
    page.goto(f"{server.url}/login?token={server.demonstrator_token}"
              f"&next={quote('/studio' + query, safe='/')}")
    _wait_js(page, "() => Boolean(window.dexStudio && window.dexStudio.session)", 30,
             "the page's studio session")
    session_id = page.evaluate("window.dexStudio.session.id")
    return context, network, page, session_id


def test_studio_records_a_demo_driven_over_the_websocket(browser, server):
    from backend.retarget.synthetic import SyntheticDemonstrator
    from backend.sim import tasks

    started = time.monotonic()

    def phase(name: str) -> None:  # shown with -s or on failure: where a slow run spent time
        print(f"[{time.monotonic() - started:6.1f} s] {name}")

    api = server.client(server.demonstrator_token)
    # No MediaPipe (an external tracker drives the hand; the webcam test loads it) and no
    # countdown (the hands-free test covers it): the page's CPU goes to the scene.
    context, network, page, session_id = _open_studio(
        browser, server, "?mediapipe=0&countdown=0&fixedDpr=0.4")
    phase("page has a session")
    try:
        bodies = _wait_for_bodies(page, 28)
        phase("scene holds the hand")
        palm_before = bodies["/studio/bodies/palm"]
        # viser's client came from this server, and nothing else was even attempted.
        assert any("/viser/" in url for url in network.requests)
        assert all(url.startswith(("http://127.0.0.1:", "ws://127.0.0.1:"))
                   for url in network.requests), network.requests
        assert network.blocked == []

        # Drive the hand: the synthetic demonstrator's keypoints from this layout.
        patched = api.patch(f"/api/studio/sessions/{session_id}",
                            json={"input_source": "stream", "max_record_steps": 2000})
        assert patched.status_code == 200, patched.text
        reset = api.post(f"/api/studio/sessions/{session_id}/reset", json={"seed": 7}).json()
        init = {k: np.asarray(v) for k, v in reset["init_state"].items()}
        phase("session reset")
        demo = SyntheticDemonstrator(tasks.load("relocate"), seed=5)
        frames = [f.to_json() for f in demo.episode(init, steps=120, seed=5)]
        phase("synthetic frames")
        # Record with the page's own buttons (cookie auth + CSRF header), stream meanwhile.
        def recording_state() -> str:
            return api.get(f"/api/studio/sessions/{session_id}").json()["recording"]["state"]

        page.click("#record")
        _wait_js(page, "() => document.querySelector('#record').classList.contains('active')",
                 15, "the page to show the recording")
        assert recording_state() == "recording"
        phase("recording")
        _shot(page, "recording")
        states = stream_keypoints(server.url, server.demonstrator_token, session_id, frames)
        phase("streamed")
        assert states and states[-1]["recording"]
        assert states[-1]["tracking"] == "ok" and states[-1]["tracking_error_mm"] is not None
        # The stream has ended: half a second later the page says the hand is lost, and
        # still shows the last retargeting error as a number.
        _wait_js(page, "() => !document.querySelector('#tracking-badge').hidden && "
                 "/hand lost/.test(document.querySelector('#tracking-badge').textContent)", 30,
                 "the page to report the lost hand")
        assert re.fullmatch(r"\d+ mm", page.text_content("#tracking-error"))
        _shot(page, "hand-lost")
        # The control loop records every tick, frames or not: wait for the steps instead of
        # assuming the 1.2 s of streaming gave 100 ticks (a loaded machine ticks slower).
        deadline = time.monotonic() + 120
        while (api.get(f"/api/studio/sessions/{session_id}").json()["recording"]["steps"] <= 100
               and time.monotonic() < deadline):
            page.wait_for_timeout(200)
        page.click("#stop")
        deadline = time.monotonic() + 15
        while recording_state() != "stopped" and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        steps = api.get(f"/api/studio/sessions/{session_id}").json()["recording"]["steps"]
        assert steps > 100
        page.click("#save")
        _wait_js(page, "() => /saved demo \\d+/.test(document.querySelector('#log').textContent)",
                 15, "the page to report the saved demo")

        listed = api.get("/api/demos", params={"source": "stream"}).json()["demos"]
        assert [(d["task"], d["source"], d["length"]) for d in listed] == [
            ("relocate", "stream", steps)]
        assert listed[0]["has_keypoints"] and listed[0]["demonstrator"] == "anonymous"
        log_text = page.evaluate("() => document.querySelector('#log').textContent")
        assert f"saved demo {listed[0]['id']} ({steps} steps)" in log_text

        # The browser's scene followed the hand.
        deadline = time.monotonic() + 30
        moved = 0.0
        while time.monotonic() < deadline and moved < 0.02:
            palm_now = _wait_for_bodies(page, 28)["/studio/bodies/palm"]
            moved = float(np.linalg.norm(np.subtract(palm_now, palm_before)))
            page.wait_for_timeout(500)
        assert moved >= 0.02, f"palm moved only {moved:.3f} m in the browser's scene"

        phase("the browser's palm moved")
        _shot(page, "scene")

        # A second page gets a session of its own.
        context2, network2, page2, session2 = _open_studio(browser, server, "?mediapipe=0&fixedDpr=0.4")
        try:
            assert session2 != session_id
            _wait_for_bodies(page2, 28)
            phase("second page's scene")
            first = api.get(f"/api/studio/sessions/{session_id}").json()
            second = api.get(f"/api/studio/sessions/{session2}").json()
            assert first["viewers"] == 1 and second["viewers"] == 1
            assert second["frames_accepted"] == 0 and second["recording"]["state"] == "idle"
            assert first["frames_accepted"] > 0
            # Without a camera: teleoperation from the page's input selector puts the wrist
            # gizmo into this page's scene only.
            page2.select_option("#source", "teleop")
            _wait_js(_viser_frame(page2), "() => Boolean(window.__viserSceneTree && "
                     "window.__viserSceneTree.getState()['/studio/teleop/wrist'])", 30,
                     "the teleop gizmo")
            assert not _viser_frame(page).evaluate(
                "() => Boolean(window.__viserSceneTree.getState()['/studio/teleop/wrist'])")
            assert network2.blocked == []
            phase("teleop gizmo")
        finally:
            context2.close()
    finally:
        context.close()


def test_hands_free_recording_with_keys_countdown_and_the_auto_loop(browser, server):
    """Space counts down and records, the scene shows it (frame, timer, steps left), Space
    stops, Enter saves, R resets to the next layout, Esc cancels a countdown; with the
    hands-free loop on, a recording that stops at its step limit is discarded (the idle hand
    did not succeed), the next layout is set and the next countdown starts, mouse-free."""
    api = server.client(server.demonstrator_token)
    context, _network, page, sid = _open_studio(browser, server, "?mediapipe=0&fixedDpr=0.4")
    try:
        _wait_for_bodies(page, 28)
        path = f"/api/studio/sessions/{sid}"
        # Long enough that only Space stops it (the horizon would stop it at 2 s).
        assert api.patch(path, json={"input_source": "stream", "max_record_steps": 5000}
                         ).status_code == 200

        def recording() -> dict:
            return api.get(path).json()["recording"]

        unfocus = "() => document.activeElement && document.activeElement.blur()"
        page.evaluate(unfocus)  # keys go to the page, not a field (as after a click on the scene)
        page.keyboard.press("Space")
        _wait_js(page, "() => !document.querySelector('#countdown').hidden", 10, "the countdown")
        _shot(page, "countdown")
        _wait_js(page, "() => document.querySelector('#scene').classList.contains('recording')",
                 30, "the recording frame")
        _wait_js(page, "() => /REC .* steps left/.test(document.querySelector('#rec-indicator')"
                 ".textContent)", 10, "the recording timer")
        _shot(page, "rec-indicator")
        assert recording()["state"] == "recording"
        page.keyboard.press("Space")
        deadline = time.monotonic() + 30
        while recording()["state"] != "stopped" and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        assert recording()["state"] == "stopped"
        # The take's verdict, right after the stop: an idle hand never reached the ball.
        _wait_js(page, "() => !document.querySelector('#take-verdict').hidden", 15, "the verdict")
        assert page.get_attribute("#take-verdict", "data-verdict") == "re-record"
        verdict = page.inner_text("#take-verdict")
        assert "re-record" in verdict and "✘" in verdict, verdict
        # Backspace: this take is dropped and the countdown starts again, mouse-free.
        page.keyboard.press("Backspace")
        _wait_js(page, "() => /discarded \\d+ steps/.test(document.querySelector('#log').textContent)",
                 15, "the discarded take")
        # The server's state, not the scene's frame: the frame follows status polls, and on a
        # loaded machine it may still show the first take while the countdown runs (a Space
        # then cancels the countdown instead of stopping a take).
        deadline = time.monotonic() + 30
        while recording()["state"] != "recording" and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        assert recording()["state"] == "recording", "the new take did not start"
        _wait_js(page, "() => window.dexStudio.session.recording.state === 'recording'", 30,
                 "the page to know the new take is recording")
        page.keyboard.press("Space")
        deadline = time.monotonic() + 30
        while recording()["state"] != "stopped" and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        assert recording()["state"] == "stopped"
        before = api.get("/api/demos", params={"source": "stream"}).json()["total"]
        page.keyboard.press("Enter")
        _wait_js(page, "() => /saved demo \\d+/.test(document.querySelector('#log').textContent)",
                 30, "the saved demo")
        assert api.get("/api/demos", params={"source": "stream"}).json()["total"] == before + 1
        saved = api.get("/api/demos", params={"source": "stream", "descending": True,
                                              "limit": 1}).json()["demos"][0]
        assert saved["quality"]["verdict"] == "re-record"
        assert f"saved demo {saved['id']}: re-record" in page.inner_text("#take-verdict")

        seed = api.get(path).json()["settings"]["seed"]
        page.keyboard.press("r")
        _wait_js(page, f"() => /reset with seed {seed + 1}/.test(document.querySelector('#log').textContent)",
                 30, "the reset to the next layout")
        page.keyboard.press("Space")
        page.keyboard.press("Escape")
        _wait_js(page, "() => /countdown cancelled/.test(document.querySelector('#log').textContent)",
                 10, "the cancelled countdown")
        assert recording()["state"] == "idle"

        # The loop: short recordings that stop by themselves.
        assert api.patch(path, json={"max_record_steps": 30}).status_code == 200
        page.check("#auto-loop")  # focus stays on the checkbox: Space is still ours
        page.keyboard.press("Space")
        _wait_js(page, "() => /discarded \\d+ steps/.test(document.querySelector('#log').textContent)",
                 60, "the loop to discard the failed episode")
        _wait_js(page, f"() => /reset with seed {seed + 2}/.test(document.querySelector('#log').textContent)",
                 30, "the loop's reset")
        # ... and it goes round again by itself: counted down, recorded, discarded, reset.
        # (Its 0.3 s recordings can start and stop between two status polls of this test.)
        _wait_js(page, f"() => /reset with seed {seed + 3}/.test(document.querySelector('#log').textContent)",
                 90, "the loop's second round")
        _shot(page, "hands-free")
        page.uncheck("#auto-loop")
    finally:
        context.close()


# The page's fetch, with every status poll's answer handed over 0.4 s after the server gave
# it: a poll sent just before a command's answer then arrives after it, with the older state.
LATE_STATUS = """
(() => {
  const fetchNow = window.fetch.bind(window);
  window.fetch = async (url, options) => {
    const answer = await fetchNow(url, options);
    const get = !options || !options.method || options.method === "GET";
    if (get && /\\/api\\/studio\\/sessions\\/[^/?]+$/.test(String(url))) {
      await new Promise((resolve) => setTimeout(resolve, 400));
    }
    return answer;
  };
})();
"""


#: Every status answer says the loop is behind real time (as a loaded machine's would), so
#: the page's slow-motion warning can be checked without depending on this machine's speed.
SLOW_STATUS = """
(() => {
  const fetchNow = window.fetch.bind(window);
  window.fetch = async (url, options) => {
    const answer = await fetchNow(url, options);
    const get = !options || !options.method || options.method === "GET";
    if (!get || !/\\/api\\/studio\\/sessions\\/[^/?]+$/.test(String(url)) || !answer.ok) return answer;
    const body = await answer.json();
    window.__realStatus = body;
    body.real_time = { factor: 0.41, target_hz: 100, behind: true, behind_s: 3.0 };
    body.control_rate_hz = 41;
    return new Response(JSON.stringify(body), { status: answer.status, headers: answer.headers });
  };
})();
"""


def test_the_page_says_when_the_simulation_runs_in_slow_motion(browser, server):
    context, _network, page, _sid = _open_studio(
        browser, server, "?mediapipe=0&fixedDpr=0.4", init_script=SLOW_STATUS)
    try:
        _wait_js(page, "() => !document.querySelector('#realtime-warning').hidden", 30,
                 "the slow-motion warning")
        text = page.evaluate("document.querySelector('#realtime-warning').textContent")
        assert "41 % of real time" in text and "41 of 100 steps per second" in text
        assert page.evaluate("document.querySelector('#rate-control').classList.contains('behind')")
        # What the server itself sends (before the script's change): the monitor's fields.
        real = page.evaluate("window.__realStatus.real_time")
        assert set(real) == {"factor", "target_hz", "behind", "behind_s"}
        assert real["target_hz"] == 100
        _shot(page, "slow-motion")
    finally:
        context.close()


def test_the_hands_free_loop_goes_round_when_status_answers_arrive_late(browser, server):
    """The loop's rounds are short recordings that stop by themselves. A status answer from
    before a round's start, arriving after it, once made the page forget the recording it had
    started, so it never saw it stop and the loop stalled (the test above failed so on a
    quiet machine). With every status answer late and two-step recordings, the page without
    the fix stalls in the first rounds; with it, it drops answers older than its last
    command."""
    api = server.client(server.demonstrator_token)
    context, _network, page, sid = _open_studio(
        browser, server, "?mediapipe=0&countdown=0&fixedDpr=0.4", init_script=LATE_STATUS)
    try:
        path = f"/api/studio/sessions/{sid}"
        # Two-step recordings: each stops long before a fresh poll could see it recording.
        assert api.patch(path, json={"input_source": "stream", "max_record_steps": 2}
                         ).status_code == 200
        seed = api.get(path).json()["settings"]["seed"]
        page.check("#auto-loop")
        page.keyboard.press("Space")
        rounds = 4
        _wait_js(page, f"() => /reset with seed {seed + rounds}/.test("
                 "document.querySelector('#log').textContent)", 30 + 15 * rounds,
                 f"{rounds} rounds of the loop")
        log = page.evaluate("document.querySelector('#log').textContent")
        assert log.count("discarded") >= rounds, log
        page.uncheck("#auto-loop")
    finally:
        context.close()


def test_calibration_flow_in_the_page(browser, server):
    """'Calibrate my hand': the page counts down while the demonstrator holds the open hand
    still (here: a keypoint stream of a still, noisy open hand), then the session measures and
    stores the calibration and the page shows it."""
    import threading

    from backend.retarget.synthetic import SyntheticDemonstrator
    from backend.sim import tasks
    from backend.store import Store

    api = server.client(server.demonstrator_token)
    stop = threading.Event()
    context, _network, page, sid = _open_studio(browser, server, "?mediapipe=0&fixedDpr=0.4")
    try:
        _wait_for_bodies(page, 28)
        name = "calibrating-person"
        assert api.patch(f"/api/studio/sessions/{sid}", json={
            "input_source": "stream", "demonstrator": name}).status_code == 200
        capture = SyntheticDemonstrator(tasks.load("relocate"), seed=9).neutral_capture(
            frames=50, seed=9)
        frames = [{"t": 0.01 * i, "keypoints": capture[i % len(capture)].tolist()}
                  for i in range(12_000)]  # a still hand at 100 Hz, until told to stop
        streamer = threading.Thread(target=stream_keypoints, daemon=True, args=(
            server.url, server.demonstrator_token, sid, frames, stop))
        streamer.start()
        # The hand is in view (tracked) before the demonstrator clicks.
        deadline = time.monotonic() + 60
        while (api.get(f"/api/studio/sessions/{sid}").json()["tracking"] != "ok"
               and time.monotonic() < deadline):
            page.wait_for_timeout(100)
        page.click("#calibrate")
        _wait_js(page, "() => /hold your open hand still/.test("
                 "document.querySelector('#calibration').textContent)", 10, "the countdown")
        _wait_js(page, "() => /^calibrated /.test(document.querySelector('#calibration')"
                 ".textContent) || /^not calibrated/.test(document.querySelector('#calibration')"
                 ".textContent)", 60, "the calibration result")
        text = page.text_content("#calibration")
        assert text.startswith("calibrated ") and name in text and "palm" in text, text
        _shot(page, "calibrated")
        stop.set()
        streamer.join(timeout=60)
        store = Store.open(server.db)
        try:
            stored = store.demonstrators.get_calibration(name)
        finally:
            store.close()
        assert stored is not None and stored["frames"] >= 10
        assert f"{stored['scale']:.3f}" in text
    finally:
        stop.set()
        context.close()


A11Y_JS = """() => {
  const panel = document.querySelector('#panel');
  const controls = [...panel.querySelectorAll('a[href], button, input, select, textarea')];
  const visible = (el) => el.offsetParent !== null && !el.disabled;
  const name = (el) => (el.getAttribute('aria-label') || (el.labels && el.labels.length
      ? el.labels[0].textContent : '') || (el.tagName === 'INPUT' ? '' : el.textContent)
      || el.title || '').trim();
  return {
    unnamed: controls.filter((el) => !name(el)).map((el) => el.outerHTML.slice(0, 80)),
    positiveTabindex: controls.filter((el) => el.tabIndex > 0).map((el) => el.id),
    order: controls.filter(visible).map((el) => el.id || el.textContent.trim()),
  };
}"""


def test_a_reloaded_or_closed_studio_page_ends_its_session_at_once(browser, server):
    """The page closes its session when it goes (not when the reaper finds it idle 30 s
    later): a token holds at most a few sessions, and reloads must not use them up. (A tab
    killed outright fires no event: the reaper still ends its session.)"""
    api = server.client(server.demonstrator_token)
    context, _network, page, first = _open_studio(browser, server, "?mediapipe=0&fixedDpr=0.3")
    try:
        def mine() -> set[str]:
            return {s["id"] for s in api.get("/api/studio/sessions").json()}

        others = mine() - {first}  # earlier tests' pages may still hold sessions of this token
        assert first in mine()
        for _ in range(5):  # more reloads than the per-token cap
            page.reload()
            _wait_js(page, "() => Boolean(window.dexStudio && window.dexStudio.session)", 60,
                     "a session for the reloaded page")
        current = page.evaluate("window.dexStudio.session.id")
        deadline = time.monotonic() + 20
        while mine() - others != {current} and time.monotonic() < deadline:
            time.sleep(0.2)
        assert mine() - others == {current}
        page.goto(f"{server.url}/api/me")  # leaving the studio for another page ends it too
        deadline = time.monotonic() + 20
        while current in mine() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert current not in mine()
    finally:
        context.close()


def test_studio_controls_are_labelled_and_tab_in_reading_order(browser, server):
    """Every control of the page's panel has an accessible name (label, aria-label or
    text), none forces a tab position, and Tab walks them in the order they are read."""
    context, _network, page, _sid = _open_studio(browser, server, "?mediapipe=0&fixedDpr=0.4")
    try:
        report = page.evaluate(A11Y_JS)
        assert report["unnamed"] == [] and report["positiveTabindex"] == []
        expected = report["order"]
        assert len(expected) >= 20 and {"record", "save", "calibrate", "auto-loop"} <= set(expected)
        page.focus("#panel a.nav")
        walked = []
        for _ in range(len(expected)):
            walked.append(page.evaluate("() => document.activeElement.id || "
                                        "document.activeElement.textContent.trim()"))
            page.keyboard.press("Tab")
        assert walked == expected
    finally:
        context.close()


def test_session_controls_take_their_choices_and_bounds_from_the_settings(browser, server):
    """The swarm inputs repeat no limits: they come from PSOConfig's schema (GET /api/settings),
    the bounds a session's PSO settings are checked against; the task, input and control
    selectors offer exactly SessionSettings' choices and show the session's own values."""
    from backend.retarget.pso import PSOConfig
    from backend.studio.settings import SessionSettings

    schema = PSOConfig.json_schema()["properties"]
    session_schema = SessionSettings.json_schema()["properties"]
    context, _network, page, _sid = _open_studio(browser, server,
                                                 "?mediapipe=0&source=stream&fixedDpr=0.4")
    try:
        _wait_js(page, "() => document.getElementById('pso-iterations').max !== ''", 30,
                 "the PSO inputs' bounds")
        for element, name in (("#pso-particles", "n_particles"), ("#pso-iterations", "iterations")):
            prop = schema[name]
            assert (page.get_attribute(element, "min"), page.get_attribute(element, "max"),
                    page.input_value(element)) == (str(prop["minimum"]), str(prop["maximum"]),
                                                   str(prop["default"])), name
        options = "(id) => [...document.getElementById(id).options].map((o) => o.value)"
        for element, name in (("task", "task"), ("source", "input_source"),
                              ("control", "control_mode")):
            assert page.evaluate(options, element) == session_schema[name]["enum"], name
        # ?source=stream: the session's value is shown, not the first choice.
        assert page.input_value("#source") == "stream" and page.input_value("#task") == "relocate"
    finally:
        context.close()


def _write_y4m(path: Path, frames: int = 60, width: int = 320, height: int = 240) -> None:
    """A small Y4M video (what Chromium's fake capture device reads): a bright blob moving
    over a dark background. Not a hand: no hand video comes with any package here."""
    with path.open("wb") as fh:
        fh.write(f"YUV4MPEG2 W{width} H{height} F30:1 Ip A1:1 C420jpeg\n".encode())
        yy, xx = np.mgrid[0:height, 0:width]
        for k in range(frames):
            cx = width * (0.2 + 0.6 * k / frames)
            luma = np.where((xx - cx) ** 2 + (yy - height / 2) ** 2 < 900, 220, 30).astype(np.uint8)
            chroma = np.full((height // 2, width // 2), 128, np.uint8)
            fh.write(b"FRAME\n" + luma.tobytes() + chroma.tobytes() + chroma.tobytes())


def test_the_webcam_path_runs_on_camera_frames(browser, server, tmp_path):
    """Chromium's fake capture device plays a video file as the webcam: the page starts the
    camera, MediaPipe Hands (from our server) processes its frames, and the page reports
    what it sees. What this cannot show: the frames hold no hand (no hand video can be had
    from a package here), so MediaPipe finds none, and the keypoints → retargeter → robot
    part of the webcam path is covered by the keypoint-stream tests instead."""
    video = tmp_path / "camera.y4m"
    _write_y4m(video)
    args = [*CHROMIUM_ARGS, "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
            f"--use-file-for-fake-video-capture={video}"]
    # A Chromium of its own (the camera flags are per process), from the module's Playwright:
    # a second sync_playwright() inside the first one's event loop is refused.
    camera_browser = browser.browser_type.launch(executable_path=CHROMIUM, args=args)
    try:
        context = camera_browser.new_context(viewport={"width": 1100, "height": 700},
                                             permissions=["camera"])
        # MediaPipe keeps this page's main thread busy: clicks and screenshots get the
        # screenshots' longer limit too.
        context.set_default_timeout(SCREENSHOT_TIMEOUT_MS)
        network = Network(context)
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"{server.url}/login?token={server.demonstrator_token}"
                  "&next=/studio?fixedDpr=0.4")
        _wait_js(page, "() => window.dexStudio && window.dexStudio.handsReady === true", 180,
                 "MediaPipe Hands")
        # MediaPipe Hands (script, wasm, models) came from this server, nothing else was
        # even attempted.
        fetched = {url.rsplit("/", 1)[-1] for url in network.requests if "/static/mediapipe/" in url}
        assert set(MEDIAPIPE_FILES) <= fetched, fetched
        assert any(f.endswith(".wasm") for f in fetched)
        assert all(url.startswith(("http://127.0.0.1:", "ws://127.0.0.1:"))
                   for url in network.requests), network.requests
        assert network.blocked == []
        page.click("#camera-start")
        _wait_js(page, "() => document.querySelector('#video').readyState >= 2 && "
                 "document.querySelector('#video').videoWidth === 320", 30,
                 "the camera's frames in the page")
        # Counted, not timed: MediaPipe on software rendering may manage well under one
        # frame a second on a loaded machine, which a per-second rate would read as 0.
        _wait_js(page, "() => (window.dexStudio.cameraResults || 0) >= 3", 180,
                 "MediaPipe results on camera frames")
        _wait_js(page, "() => /no hand in view/.test("
                 "document.querySelector('#tracking-badge').textContent)", 30,
                 "the page to say it sees no hand")
        assert page.is_enabled("#camera-stop") and not page.is_enabled("#camera-start")
        # The page paints between inferences (the tracker rests as long as each took) and
        # says how it keeps up; the rates themselves are benchmarks/studio.py's.
        _wait_js(page, "() => window.dexStudio.pageFps > 0 && window.dexStudio.trackHz > 0", 60,
                 "the page to paint and report its tracking rate while tracking")
        # Stop before the screenshot: while MediaPipe runs on software WebGL beside a loaded
        # machine's other work the page may paint no frame for minutes, and a screenshot (or
        # a Playwright click, which waits for frames to see the button stand still) waits for
        # one; the suite once timed out there after 180 s. The button's own handler, from a
        # script, needs only the main thread.
        page.evaluate("() => document.querySelector('#camera-stop').click()")
        _wait_js(page, "() => !document.querySelector('#camera-start').disabled", 30,
                 "the camera to stop")
        stopped_at = page.evaluate("() => window.dexStudio.cameraResults")
        page.wait_for_timeout(3000)
        # At most the one frame MediaPipe had in hand when the camera stopped is still reported.
        assert page.evaluate("() => window.dexStudio.cameraResults") - stopped_at <= 1
        # The camera itself is released (its light goes off), not just no longer read.
        assert page.evaluate("() => document.querySelector('#video').srcObject.getTracks()"
                             ".every((t) => t.readyState === 'ended')")
        _shot(page, "fake-camera-stopped")
        assert not errors, errors
    finally:
        camera_browser.close()
