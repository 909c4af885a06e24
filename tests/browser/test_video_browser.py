"""Videos on the dashboard in real headless Chromium against a real `dexstudio serve`: the
demo page plays the demo's video, a finished run's page plays its final policy's evaluation
episodes, and a run whose worker could not render says so with the worker's reason.

The videos are checked as a viewer would see them: the <video> element reaches readyState ≥ 2
(HAVE_CURRENT_DATA), has a duration, advances when played, and a frame drawn onto a canvas
is not blank. The run without a video is trained by a worker started with MUJOCO_GL=glfw
and no display: MuJoCo's real failure on a headless machine without EGL. Frames are the
test suite's 64×48 (tests/conftest.py). Every request that does not go to 127.0.0.1 fails
the test; screenshots go to test-artifacts/.
"""

from __future__ import annotations

import contextlib
import os
import signal

import pytest

from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.browser import guarded_page, require_chromium
from tests.helpers.server import Server, WorkerProcess, dexstudio, make_token, wait_for

pytestmark = pytest.mark.browser

BC = {"epochs": 1, "eval_episodes": 1}
SHORT = {"horizon": 30}
# Plays the page's video and samples a frame through a canvas.
PLAY = """async (selector) => {
  const v = document.querySelector(selector);
  const failed = (why) => ({ failed: why, readyState: v.readyState, error: v.error && v.error.code });
  if (v.readyState < 2) {
    const why = await new Promise((ok) => {
      v.addEventListener("loadeddata", () => ok(null), { once: true });
      v.addEventListener("error", () => ok("error event"), { once: true });
      setTimeout(() => ok("no frame within 20 s"), 20000);
    });
    if (why) return failed(why);
  }
  await v.play();
  const start = v.currentTime;
  await new Promise((ok) => setTimeout(ok, 400));
  const c = document.createElement("canvas");
  c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext("2d");
  g.drawImage(v, 0, 0);
  const px = g.getImageData(0, 0, c.width, c.height).data;
  let sum = 0, sq = 0;
  for (let i = 0; i < px.length; i += 4) { const y = (px[i] + px[i + 1] + px[i + 2]) / 3; sum += y; sq += y * y; }
  const n = px.length / 4, mean = sum / n;
  return { readyState: v.readyState, duration: v.duration, advanced: v.currentTime - start,
           width: v.videoWidth, height: v.videoHeight, mean, std: Math.sqrt(sq / n - mean * mean) };
}"""


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A server without workers; one run trained by a worker that renders, one by a worker
    that cannot (MUJOCO_GL=glfw without a display)."""
    require_chromium()
    db = tmp_path_factory.mktemp("video") / "video.sqlite"
    dexstudio("demos", "import", str(require_shared(DOOR_DEMOS)), "--task", "door", db=db)
    token = make_token(db, role="researcher", name="video-researcher")
    server = Server(db, workers=0).wait_ready()
    try:
        with server.client(token) as client:
            def train(extra_env: dict[str, str]) -> int:
                response = client.post("/api/runs", json={"preset": "BC", "task": "door",
                                                          "config": BC, "demos": "ids:1,2",
                                                          "task_overrides": SHORT})
                assert response.status_code == 201, response.text
                run_id = response.json()["runs"][0]["id"]
                worker = WorkerProcess(db, extra_env=extra_env)
                try:
                    wait_for(lambda: client.get(f"/api/runs/{run_id}").json()["status"]
                             in ("succeeded", "failed"), timeout=120, what=f"run {run_id}")
                finally:
                    worker.stop()
                assert client.get(f"/api/runs/{run_id}").json()["status"] == "succeeded"
                return run_id

            server.rendered = train({})
            server.unrendered = train({"MUJOCO_GL": "glfw", "DISPLAY": ""})
        server.researcher_token = token
        yield server
    finally:
        server.stop()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.proc.pid, signal.SIGTERM)


@pytest.fixture
def page(browser, site, request):
    with guarded_page(browser, name=f"video-{request.node.name}") as tab:
        tab.goto(f"{site.url}/login?token={site.researcher_token}&next=/api/me")
        yield tab


def assert_plays(page, selector: str) -> None:
    page.wait_for_selector(f"{selector}[data-state='loaded']", timeout=60_000)
    played = page.evaluate(PLAY, selector)
    assert played["readyState"] >= 2 and played["duration"] > 0, played
    assert played["advanced"] > 0, played  # it plays, not only shows a poster frame
    assert (played["width"], played["height"]) == (64, 48), played
    assert played["std"] > 10, played  # a drawn scene, not a blank frame


def test_demo_page_plays_the_demo(page, site):
    page.goto(f"{site.url}/demos/1")
    assert_plays(page, "#demo-video")
    status = page.text_content("#demo-video-status")
    assert "re-simulates its recorded actions" in status  # the DAPG pickle has no joint positions


def test_run_page_plays_the_final_policys_evaluation_episodes(page, site):
    page.goto(f"{site.url}/runs/{site.rendered}")
    assert_plays(page, "#run-video")
    assert "1 evaluation episode(s) of the final policy" in page.text_content("#run-video-status")


def test_run_page_says_why_there_is_no_video(page, site):
    page.goto(f"{site.url}/runs/{site.unrendered}")
    page.wait_for_selector("#run-video[data-state='unavailable']", state="attached", timeout=30_000)
    status = page.text_content("#run-video-status")
    assert status.startswith("Video unavailable: rendering failed on the worker")
    assert "MUJOCO_GL glfw" in status and "libegl1" in status
    assert not page.is_visible("#run-video")
