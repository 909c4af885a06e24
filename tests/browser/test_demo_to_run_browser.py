"""The demonstrate → train loop in the product's own entry points, end to end in Chromium:
keypoints streamed into a studio session (like any external tracker), recorded and saved
through REST, then on the Demos page the researcher selects exactly those demos and clicks
"Train on selected"; the run page of the launched run shows its first metric, computed by the
server's own local worker. A velocity-control recording launches a run in the velocity MDP,
and a selection that mixes the two control modes is refused on the page."""

from __future__ import annotations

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

EPISODES = 2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    require_chromium()
    srv, srv.researcher_token = server_with_token(
        tmp_path_factory.mktemp("loop") / "loop.sqlite", "researcher", "loop-researcher", workers=1)
    yield srv
    srv.stop()


def _record_in_the_studio(server, client) -> list[int]:
    """EPISODES streamed relocate episodes saved as demos; returns their ids."""
    from backend.retarget.synthetic import SyntheticDemonstrator
    from backend.sim import tasks

    created = client.post("/api/studio/sessions", json={
        "task": "relocate", "demonstrator": "loop-person", "input_source": "stream",
        "pso_enabled": True})
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    demonstrator = SyntheticDemonstrator(tasks.load("relocate"), seed=3)
    ids = []
    for episode in range(EPISODES):
        if episode == EPISODES - 1:  # the last one with velocity control
            patched = client.patch(f"/api/studio/sessions/{sid}", json={"control_mode": "velocity"})
            assert patched.status_code == 200, patched.text
        reset = client.post(f"/api/studio/sessions/{sid}/reset", json={"seed": 40 + episode})
        init = {k: np.asarray(v) for k, v in reset.json()["init_state"].items()}
        frames = [f.to_json() for f in demonstrator.episode(init, steps=60, seed=episode)]
        assert client.post(f"/api/studio/sessions/{sid}/recording/start").status_code == 200
        states = stream_keypoints(server.url, server.researcher_token, sid, frames)
        assert states and states[-1]["recording"]
        assert client.post(f"/api/studio/sessions/{sid}/recording/stop").status_code == 200
        saved = client.post(f"/api/studio/sessions/{sid}/recording/save",
                            json={"tags": ["loop-test"]})
        assert saved.status_code == 200, saved.text
        ids.append(saved.json()["demo_id"])
    client.delete(f"/api/studio/sessions/{sid}")
    return ids


def test_recorded_demos_are_selected_and_trained_from_the_demos_page(server):
    from playwright.sync_api import sync_playwright

    with server.client(server.researcher_token) as client:
        ids = _record_in_the_studio(server, client)
        # Two recorded; only the first is selected, so the run must use that one alone.
        listed = client.get("/api/demos", params={"tag": "loop-test"}).json()["demos"]
        assert sorted(d["id"] for d in listed) == sorted(ids)

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            context = browser.new_context(viewport={"width": 1400, "height": 1000})
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            try:
                page.goto(f"{server.url}/login?token={server.researcher_token}"
                          "&next=/demos?tag=loop-test")
                page.wait_for_selector("body[data-ready='1']", timeout=60_000)
                page.check(f"input[aria-label='select demo {ids[0]}']")
                assert page.is_enabled("#train-selected")
                page.select_option("#train-preset", "BC")
                page.fill("#train-seeds", "4")
                page.fill("#train-name", "from the studio")
                page.click("#train-selected")
                link = page.wait_for_selector("a.launched-run", timeout=60_000)
                run_id = int(link.get_attribute("href").rsplit("/", 1)[-1])
                run = client.get(f"/api/runs/{run_id}").json()
                assert (run["algo"], run["task"], run["seed"], run["name"]) == (
                    "bc", "relocate", 4, "from the studio")
                assert run["demo_ids"] == [ids[0]]  # exactly the selection
                assert run["task_overrides"] == {}
                first_href = link.get_attribute("href")
                # Position and velocity demos together: refused, naming both.
                page.check(f"input[aria-label='select demo {ids[-1]}']")
                page.click("#train-selected")
                page.wait_for_selector(".flash-error", timeout=30_000)
                assert "position and velocity" in page.text_content(".flash-error")
                # The velocity recording alone: a run in the velocity-control MDP.
                page.uncheck(f"input[aria-label='select demo {ids[0]}']")
                page.click("#train-selected")
                page.wait_for_function(
                    "first => [...document.querySelectorAll('a.launched-run')].some("
                    "a => a.getAttribute('href') !== first)", arg=first_href, timeout=60_000)
                velocity_run = client.get(f"/api/runs/{run_id + 1}").json()
                assert velocity_run["demo_ids"] == [ids[-1]]
                assert velocity_run["task_overrides"] == {"control": "velocity"}
                page.goto(f"{server.url}{first_href}")
                page.wait_for_url(f"**/runs/{run_id}", timeout=60_000)
                # The first metric, from the local worker, drawn on the run page.
                page.wait_for_function(
                    "() => window.__dexPlots && window.__dexPlots.success && "
                    "window.__dexPlots.success.traces.length > 0 && "
                    "window.__dexPlots.success.traces[0].y.length >= 1", timeout=300_000)
                metrics = client.get(f"/api/runs/{run_id}/metrics").json()["metrics"]
                assert metrics and metrics[0]["iteration"] >= 0
                drawn = page.evaluate("() => window.__dexPlots.success.traces[0].y.length")
                assert 1 <= drawn <= len(client.get(f"/api/runs/{run_id}/metrics").json()["metrics"])
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "loop-run-page.png"), full_page=True,
                                timeout=SCREENSHOT_TIMEOUT_MS)
            finally:
                context.close()
                browser.close()
            assert not errors, errors
