"""The experiment dashboard in real headless Chromium against a real `dexstudio serve`.

One server (one local worker) on a temporary database with the DAPG door demos and three
relocate demos rolled out from the released DAPG policy. The fixture queues, through the
REST API, two groups of two tiny BC runs (the compare page) and a tiny AIRL run on relocate
with a checkpoint every iteration (the reward maps); the first test launches a DAPG run
from the generated form and watches it live. Figures are read through the pages' test hook
(`window.__dexPlots[name].traces`, plain arrays), never from pixels. Every request that does
not go to 127.0.0.1 is aborted and fails the test; screenshots go to test-artifacts/.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import signal
import zipfile
from pathlib import Path

import pytest

from tests.conftest import DOOR_DEMOS, POLICIES, require_shared
from tests.helpers.browser import (
    ARTIFACTS,
    SCREENSHOT_TIMEOUT_MS,
    guarded_page,
    require_chromium,
)
from tests.helpers.server import Server, dexstudio, make_token, wait_for

pytestmark = pytest.mark.browser

BC = {"epochs": 3, "eval_episodes": 2}
AIRL = {"iterations": 2, "trajectories": 4, "eval_episodes": 2, "checkpoint_every": 1}
LIVE_ITERATIONS = 8


def stop_server(server: Server) -> None:
    """Stop `serve` by its PID, then what is left of its process group: its local workers
    (uvicorn re-raises SIGTERM after its shutdown, so `serve` can exit before stopping them)."""
    server.stop()
    with contextlib.suppress(ProcessLookupError):  # no process of the group is left
        os.killpg(server.proc.pid, signal.SIGTERM)


@pytest.fixture(scope="module")
def dash(tmp_path_factory):
    require_chromium()
    db = tmp_path_factory.mktemp("dashboard") / "dashboard.sqlite"
    dexstudio("demos", "import", str(require_shared(DOOR_DEMOS)), "--task", "door", db=db)
    dexstudio("demos", "generate", "--task", "relocate", "--episodes", "3", "--envs", "3",
              "--policy", str(require_shared(POLICIES / "relocate-v0.pickle")), db=db)
    token = make_token(db, role="researcher", name="browser-researcher")
    server = Server(db, workers=1).wait_ready()
    try:
        with server.client(token) as client:
            def launch(**body):
                response = client.post("/api/runs", json=body)
                assert response.status_code == 201, response.text
                return response.json()

            server.groups = [launch(preset="BC", task="door", seeds=[0, 1], config=BC, name="bc-a"),
                             launch(preset="BC", task="door", seeds=[0, 1], name="bc-b",
                                    config={**BC, "lr": 0.01})]
            server.airl = launch(algo="airl", task="relocate", config=AIRL,
                                 task_overrides={"horizon": 30})["runs"][0]["id"]
        server.researcher_token = token
        yield server
    finally:
        stop_server(server)


@pytest.fixture
def page(browser, dash, request):
    # A reward map asked for before the run's first checkpoint is a normal 404; tests add
    # what they provoke to page.expected_failures.
    with guarded_page(browser, name=f"dashboard-{request.node.name}",
                      viewport={"width": 1400, "height": 1000}, accept_downloads=True,
                      expected_failures=("/reward-map",)) as tab:
        tab.goto(f"{dash.url}/login?token={dash.researcher_token}&next=/api/me")
        yield tab


def api(dash, path: str, **params):
    with dash.client(dash.researcher_token) as client:
        response = client.get(path, params=params)
        assert response.status_code == 200, response.text
        return response.json()


def wait_run(dash, run_id: int, timeout: float = 180) -> dict:
    return wait_for(lambda: (r := api(dash, f"/api/runs/{run_id}"))["status"] in
                    ("succeeded", "failed", "cancelled") and r, timeout=timeout, what=f"run {run_id}")


def traces(page, name: str) -> list[dict]:
    return page.evaluate("(name) => (window.__dexPlots[name] || {traces: []}).traces", name)


def ready(page, path: str, dash) -> None:
    page.goto(dash.url + path)
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)


# ====================================================================== launch and watch live
def test_launch_from_form_and_watch_the_curve_grow_live(page, dash):
    ready(page, "/runs", dash)
    page.select_option("#launch-preset", "DAPG")
    page.select_option("#launch-task", "door")
    assert page.input_value("#launch-algo") == "dapg"
    # The form is generated from the config schema: defaults, descriptions and ranges shown.
    catalogue = api(dash, "/api/algorithms")
    schema = next(a for a in catalogue["algorithms"] if a["algo"] == "dapg")["config_schema"]
    fields = page.eval_on_selector_all("#config-fields [data-field]", "els => els.map(e => e.dataset.field)")
    assert set(fields) == set(schema["properties"]) - {"seed"}
    assert page.input_value("#cfg-trajectories") == str(schema["properties"]["trajectories"]["default"])
    assert float(page.get_attribute("#cfg-step_size", "max")) == schema["properties"]["step_size"]["maximum"]
    help_text = page.text_content("[data-field='lambda0'] .help")
    assert help_text == schema["properties"]["lambda0"]["description"]
    # The task settings come from TaskConfig's schema, their placeholders from the task's defaults.
    task_schema = api(dash, "/api/settings")["task"]["properties"]
    task_fields = page.eval_on_selector_all("#task-fields [data-field]", "els => els.map(e => e.dataset.field)")
    assert task_fields == [f"task_overrides.{name}" for name in task_schema if name != "name"]
    assert float(page.get_attribute("#task-horizon", "max")) == task_schema["horizon"]["maximum"]
    assert page.get_attribute("#task-horizon", "placeholder") == "task default: 200"
    page.select_option("#launch-task", "pen")
    assert page.get_attribute("#task-horizon", "placeholder") == "task default: 100"
    page.select_option("#launch-task", "door")

    # A selector that selects nothing is refused by the server, naming the field.
    page.expected_failures.append(f"{dash.url}/api/runs")
    page.select_option("#demo-kind", "tag")
    page.fill("#demo-value", "no-such-tag")
    page.click("#launch-submit")
    page.wait_for_selector(".flash-error", timeout=30_000)
    assert "demos" in page.text_content(".flash-error")
    assert "invalid" in page.get_attribute("[data-field='demos']", "class")
    page.click(".flash-error .flash-close")
    page.expected_failures.pop()
    page.select_option("#demo-kind", "all")
    page.wait_for_function("() => document.querySelector('#demo-count').dataset.count === '25'")

    for name, value in (("iterations", LIVE_ITERATIONS), ("trajectories", 8), ("eval_episodes", 2)):
        page.fill(f"#cfg-{name}", str(value))
    page.fill("#task-horizon", "100")
    page.fill("#launch-seeds", "7")
    page.click("#launch-submit")
    link = page.wait_for_selector("a.launched-run", timeout=30_000)
    run_id = int(page.get_attribute("#launch-form", "data-last-runs"))
    record = api(dash, f"/api/runs/{run_id}")
    assert (record["algo"], record["preset"], record["task"], record["seed"]) == ("dapg", "DAPG", "door", 7)
    assert record["config"]["iterations"] == LIVE_ITERATIONS and record["config"]["trajectories"] == 8
    assert record["task_overrides"] == {"horizon": 100} and len(record["demo_ids"]) == 25

    link.click()
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    page.evaluate("window.__notReloaded = true")
    first = wait_for(lambda: len((traces(page, "success") or [{"y": []}])[0]["y"]) or None,
                     timeout=180, what="the first success point")
    # Zoom in: live redraws must keep it.
    page.evaluate("Plotly.relayout(document.querySelector('#plot-success'), {'xaxis.range': [2, 6]})")
    page.wait_for_function("() => window.__dexLive.status === 'succeeded'", timeout=180_000)
    page.wait_for_function(f"() => window.__dexPlots.success.traces[0].y.length === {LIVE_ITERATIONS}", timeout=30_000)
    live = page.evaluate("window.__dexLive")
    assert first < LIVE_ITERATIONS, "the run finished before the page saw it grow"
    assert live["metricEvents"] >= LIVE_ITERATIONS - first
    assert page.evaluate("window.__notReloaded") is True
    assert page.evaluate("document.querySelector('#plot-success').layout.xaxis.range") == [2, 6]
    success = traces(page, "success")[0]
    metrics = api(dash, f"/api/runs/{run_id}/metrics")["metrics"]
    assert success["x"] == [m["iteration"] for m in metrics]
    assert success["y"] == [m["success_rate"] for m in metrics]
    assert page.query_selector_all("a.policy-download")  # final/best/latest downloads offered
    assert page.get_attribute("a[href^='/studio?run=']", "href") == f"/studio?run={run_id}"


# ====================================================================== compare
def test_a_run_recorded_by_a_script_is_found_by_tag_and_name_and_annotated(page, dash):
    from backend.client import Client

    client = Client(dash.url, dash.researcher_token)
    with client.start_run(task="relocate", algo="my-script", iterations=2, tags=["from-script"],
                          name="zebra script run") as run:
        run.log(1, success_rate=0.2, return_mean=10.0)
        run.log(2, success_rate=0.4, return_mean=20.0)
    ready(page, "/runs?tag=from-script", dash)
    rows = page.locator("#runs-table tbody tr[data-run-id]")
    assert [int(x) for x in rows.evaluate_all("rs => rs.map(r => r.dataset.runId)")] == [run.id]
    page.fill("#run-filters input[name=tag]", "")
    page.fill("#run-filters input[name=q]", "ZEBRA")
    page.wait_for_function("() => location.search.includes('q=ZEBRA') && "
                           "!location.search.includes('tag=')")
    page.wait_for_function(f"() => [...document.querySelectorAll('#runs-table tbody tr')]"
                           f".map(r => r.dataset.runId).join() === '{run.id}'")

    ready(page, f"/runs/{run.id}", dash)
    success = next(t for t in traces(page, "success") if t["name"] == "evaluation (mean action)")
    assert success["y"] == [0.2, 0.4]
    assert page.input_value("#run-tags") == "from-script"
    page.fill("#run-tags", "paper, fig-5.3")
    page.fill("#run-notes", "first try from my own script")
    page.click("#run-info-save")
    page.wait_for_selector(".flash:has-text('saved')")
    record = api(dash, f"/api/runs/{run.id}")
    assert (record["tags"], record["notes"]) == (["paper", "fig-5.3"],
                                                 "first try from my own script")
    page.fill("#run-tags", "x" * 70)  # too long: refused, and the saved tags stay
    page.expected_failures.append(f"/api/runs/{run.id}")
    page.click("#run-info-save")
    page.wait_for_selector(".flash-error:has-text('bad tag')")
    assert api(dash, f"/api/runs/{run.id}")["tags"] == ["paper", "fig-5.3"]


def test_compare_two_groups_mean_band_and_csv(page, dash):
    group_ids = [g["group_id"] for g in dash.groups]
    for group in dash.groups:
        for run in group["runs"]:
            assert wait_run(dash, run["id"])["status"] == "succeeded"
    ready(page, f"/compare?groups={','.join(group_ids)}", dash)
    page.select_option("#compare-metric", "eval_return_mean")
    page.select_option("select[name=mode]", "band+runs")
    page.wait_for_function("() => window.__dexPlots.compare.traces.filter(t => t.meta.role === 'run').length === 4")
    plotted = traces(page, "compare")
    metrics = {run["id"]: api(dash, f"/api/runs/{run['id']}/metrics")["metrics"]
               for group in dash.groups for run in group["runs"]}
    for group in dash.groups:
        mine = [t for t in plotted if t["meta"]["group"] == group["group_id"]]
        (mean,) = [t for t in mine if t["meta"]["role"] == "mean"]
        (band,) = [t for t in mine if t["meta"]["role"] == "band"]
        runs = [t for t in mine if t["meta"]["role"] == "run"]
        assert "(N=2)" in mean["name"] and band["fill"] == "toself" and len(runs) == 2
        values = [[m["eval_return_mean"] for m in metrics[r["id"]]] for r in group["runs"]]
        expected = [sum(v) / 2 for v in zip(*values, strict=True)]
        stds = [abs(a - b) / 2 for a, b in zip(*values, strict=True)]
        assert mean["x"] == [1, 2, 3]
        assert mean["y"] == pytest.approx(expected, rel=1e-12)
        n = len(mean["x"])
        assert band["y"][:n] == pytest.approx([m + s for m, s in zip(expected, stds, strict=True)], rel=1e-9)
        assert band["y"][n:] == pytest.approx([m - s for m, s in zip(expected, stds, strict=True)][::-1], rel=1e-9)
    # The configuration difference (lr) and the seeds are in the table.
    keys = page.eval_on_selector_all("#compare-diff tbody tr[data-key]", "rows => rows.map(r => r.dataset.key)")
    assert {"lr", "seed"} <= set(keys)

    with page.expect_download() as download_info:
        page.click("#export-csv")
    rows = list(csv.DictReader(io.StringIO(Path(download_info.value.path()).read_text())))
    for run_id, run_metrics in metrics.items():
        exported = [(int(r["iteration"]), float(r["y"])) for r in rows if r["role"] == "run" and r["run_id"] == str(run_id)]
        api_csv = list(csv.DictReader(io.StringIO(_metrics_csv(dash, run_id))))
        assert exported == [(int(r["iteration"]), float(r["eval_return_mean"])) for r in api_csv]
        assert exported == [(m["iteration"], m["eval_return_mean"]) for m in run_metrics]
    means = [r for r in rows if r["role"] == "mean"]
    assert len(means) == 6 and {r["n"] for r in means} == {"2"}

    # Smoothing and another x-axis redraw the same runs.
    page.eval_on_selector("input[name=smooth]", "el => { el.value = '0.5'; el.dispatchEvent(new Event('input')); }")
    page.select_option("select[name=x]", "wall_time_s")
    page.wait_for_function("() => window.__dexPlots.compare.xaxis === 'Wall time (s)'")
    run_id = dash.groups[0]["runs"][0]["id"]
    (smoothed,) = [t for t in traces(page, "compare") if t["meta"].get("run") == run_id]
    raw = [m["eval_return_mean"] for m in metrics[run_id]]
    ema = [raw[0]]
    for value in raw[1:]:
        ema.append(0.5 * ema[-1] + 0.5 * value)
    assert smoothed["y"] == pytest.approx(ema, rel=1e-12)
    assert smoothed["x"] == [m["wall_time_s"] for m in metrics[run_id]]


def _metrics_csv(dash, run_id: int) -> str:
    with dash.client(dash.researcher_token) as client:
        response = client.get(f"/api/runs/{run_id}/metrics", params={"format": "csv"})
        assert response.status_code == 200
        return response.text


# ====================================================================== reward maps
def test_reward_heatmap_and_distance_curve(page, dash):
    assert wait_run(dash, dash.airl)["status"] == "succeeded"
    ready(page, f"/runs/{dash.airl}", dash)
    page.wait_for_function("() => (window.__dexPlots['reward-heatmap'] || {traces: []}).traces.length > 0", timeout=30_000)
    body = api(dash, f"/api/runs/{dash.airl}/reward-map")
    heatmap = next(t for t in traces(page, "reward-heatmap") if t["type"] == "heatmap")
    assert heatmap["z"] == body["heatmap"]["values"] and heatmap["x"] == body["heatmap"]["x"]
    assert all(math.isfinite(v) for row in heatmap["z"] for v in row)
    curve = next(t for t in traces(page, "reward-distance") if t["meta"] and t["meta"]["role"] == "mean")
    assert curve["x"] == body["distance_curve"]["distance"] and curve["y"] == body["distance_curve"]["mean"]
    assert f"iteration {body['iteration']}" in page.evaluate("window.__dexPlots['reward-heatmap'].title")
    options = page.eval_on_selector_all("#reward-map-iteration option", "os => os.map(o => o.value)")
    assert options == ["latest", *[str(i) for i in sorted(body["iterations"], reverse=True)]]
    earliest = min(body["iterations"])
    page.select_option("#reward-map-iteration", str(earliest))
    page.wait_for_function(f"() => window.__dexPlots['reward-heatmap'].title.includes('(iteration {earliest})')")
    old = api(dash, f"/api/runs/{dash.airl}/reward-map", iteration=earliest)
    assert next(t for t in traces(page, "reward-heatmap") if t["type"] == "heatmap")["z"] == old["heatmap"]["values"]
    # The AIRL curves: learned reward, discriminator (overall and per class) and normaliser
    # panels have data.
    for name in ("learned-reward", "discriminator", "disc-classes", "normaliser"):
        assert any(len(t["y"]) == AIRL["iterations"] for t in traces(page, name)), name
    metrics = api(dash, f"/api/runs/{dash.airl}/metrics")["metrics"]
    by_name = {t["name"]: t for t in traces(page, "disc-classes")}
    assert by_name["mean D on demo transitions"]["y"] == [m["disc_expert_d"] for m in metrics]
    assert by_name["mean D on policy transitions"]["y"] == [m["disc_policy_d"] for m in metrics]
    # Why a run fails: the learned reward along each training demo, the page's lines equal to
    # the REST body (the three policy-made demos, all successful).
    page.wait_for_function("() => (window.__dexPlots['reward-demos'] || {traces: []}).traces.length > 0",
                           timeout=30_000)
    along = api(dash, f"/api/runs/{dash.airl}/reward-demos")
    assert along["iteration"] == AIRL["iterations"] and len(along["demos"]) == 3
    assert all(d["success"] is True and len(d["steps"]) == len(d["reward"]) for d in along["demos"])
    assert along["groups"]["successful"]["count"] == 3 and along["groups"]["failed"]["count"] == 0
    lines = [t for t in traces(page, "reward-demos") if t["meta"]["role"] == "demo"]
    assert [t["y"] for t in lines] == [d["reward"] for d in along["demos"]]
    mean = next(t for t in traces(page, "reward-demos") if t["meta"]["role"] == "mean")
    assert mean["y"] == along["groups"]["successful"]["mean"]
    assert "3 successful, 0 failed" in page.inner_text("#reward-demos-info")


# ====================================================================== demos table
def test_filter_and_sort_the_demos_table(page, dash):
    ready(page, "/demos", dash)
    assert page.get_attribute("#demos-table", "data-total") == "28"
    expected = api(dash, "/api/demos", task="door", success="true")["total"]
    page.select_option("#demo-filters select[name=task]", "door")
    page.select_option("#demo-filters select[name=success]", "true")
    page.wait_for_function(f"() => document.querySelector('#demos-table').dataset.total === '{expected}'")
    tasks = page.eval_on_selector_all("#demos-table tbody tr", "rows => rows.map(r => r.dataset.task)")
    assert tasks == ["door"] * expected
    assert "task=door" in page.url and "success=true" in page.url

    page.click("#demos-table th[data-column=length]")
    page.wait_for_function("() => document.querySelector('#demos-table th[data-column=length]').getAttribute('aria-sort') === 'ascending'")
    lengths = page.eval_on_selector_all("#demos-table tbody td[data-column=length]", "cells => cells.map(c => Number(c.textContent))")
    assert lengths == sorted(lengths) and len(lengths) == expected

    page.reload()  # filters and sorting live in the URL
    page.wait_for_selector("body[data-ready='1']")
    assert page.input_value("#demo-filters select[name=task]") == "door"
    assert page.get_attribute("#demos-table", "data-total") == str(expected)
    # Quality badges and the verdict filter (the successful human door demos: each "good" or
    # "trim", by whether they keep the door open to the end).
    badges = page.eval_on_selector_all("#demos-table tbody td[data-column=quality] .badge",
                                       "bs => bs.map(b => b.textContent)")
    assert len(badges) == expected and set(badges) <= {"good", "trim"}
    page.select_option("#demo-filters select[name=verdict]", "trim")
    trims = api(dash, "/api/demos", task="door", success="true", verdict="trim")["total"]
    page.wait_for_function(f"() => document.querySelector('#demos-table').dataset.total === '{trims}'")
    assert badges.count("trim") == trims
    page.select_option("#demo-filters select[name=verdict]", "")

    page.select_option("#demo-filters select[name=task]", "relocate")
    page.select_option("#demo-filters select[name=success]", "")
    page.wait_for_function("() => document.querySelector('#demos-table').dataset.total === '3'")
    first = page.get_attribute("#demos-table tbody tr", "data-demo-id")
    ready(page, f"/demos/{first}", dash)
    names = [t["name"] for t in traces(page, "distances")]
    assert names == ["object–target distance", "palm–object distance"]
    series = api(dash, f"/api/demos/{first}/series")["series"]
    assert traces(page, "distances")[0]["y"] == series["object_target_distance"]
    assert page.get_attribute("a[href^='/studio?demo=']", "href") == f"/studio?demo={first}"


def test_overview_counts(page, dash):
    ready(page, "/", dash)
    bars = {t["name"]: dict(zip(t["x"], t["y"], strict=True)) for t in traces(page, "demos-per-task")}
    assert bars == {"import": {"door": 25, "relocate": 0}, "policy": {"door": 0, "relocate": 3}}
    assert page.text_content("#cards .card .value") == "28"
    # The server's one local worker, alive.
    assert page.is_visible("#workers-panel") and not page.is_visible("#workers-alert")
    assert page.get_attribute("#workers tbody tr", "data-worker-state") == "running"


def test_overview_calls_out_a_worker_that_keeps_failing(browser, tmp_path):
    """A worker pool whose worker dies at every start (in-process server: the pool's command
    is the test's): the Overview names it as failing, with what it wrote to stderr."""
    import sys
    import threading

    import uvicorn

    from backend.api.app import create_app
    from backend.core.config import Settings
    from tests.helpers.server import free_port
    from workers.supervisor import Backoff, LocalWorkerPool

    settings = Settings(db=tmp_path / "failing.sqlite", auth=False, workers=1)
    failing = [sys.executable, "-c", "import sys; sys.exit('worker: cannot open the database')"]
    pool = LocalWorkerPool(settings, 1, command=failing, poll_s=0.05,
                           backoff=Backoff(base_s=0.05, cap_s=0.1, min_uptime_s=600))
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings, worker_pool=pool),
                                           host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        wait_for(lambda: server.started and pool.status()[0]["state"] == "failing",
                 timeout=120, what="the worker to be failing")
        tab = context.new_page()
        tab.goto(f"http://127.0.0.1:{port}/")
        tab.wait_for_selector("#workers-alert:not([hidden])", timeout=30_000)
        alert = tab.text_content("#workers-alert")
        assert "keep failing" in alert and "cannot open the database" in alert
        assert tab.get_attribute("#workers tbody tr", "data-worker-state") == "failing"
        ARTIFACTS.mkdir(exist_ok=True)
        tab.screenshot(path=str(ARTIFACTS / "dashboard-failing-worker.png"), full_page=True,
                       timeout=SCREENSHOT_TIMEOUT_MS)
    finally:
        context.close()
        server.should_exit = True
        thread.join(timeout=60)


def test_upload_select_tag_download_and_delete(page, dash, tmp_path):
    """The cookie session's changes (POST multipart, PATCH, DELETE) carry the CSRF header."""
    with dash.client(dash.researcher_token) as client:
        exported = client.get("/api/demos/export", params={"task": "door", "ids": "1,2", "format": "json"})
        assert exported.status_code == 200
    upload = tmp_path / "two-door-demos.json"
    upload.write_bytes(exported.content)
    ready(page, "/demos", dash)
    page.set_input_files("#upload-form input[name=file]", str(upload))
    page.select_option("#upload-form select[name=task]", "door")
    page.fill("#upload-form input[name=demonstrator]", "browser-upload")
    page.fill("#upload-form input[name=tags]", "uploaded")
    page.click("#upload-form button[type=submit]")
    page.wait_for_selector(".flash-ok", timeout=30_000)
    assert "Imported 2 door demo(s)" in page.text_content(".flash-ok")
    uploaded = api(dash, "/api/demos", tag="uploaded")
    assert uploaded["total"] == 2 and {d["demonstrator"] for d in uploaded["demos"]} == {"browser-upload"}

    page.fill("#demo-filters input[name=tag]", "uploaded")
    page.wait_for_function("() => document.querySelector('#demos-table').dataset.total === '2'")
    page.check("#demos-table thead input[type=checkbox]")
    assert page.text_content("#selection-count") == "2 selected"
    page.fill("#tag-input", "checked")
    page.click("#tag-add")
    page.wait_for_selector("text=Tagged 2 demo(s)", timeout=60_000)
    assert api(dash, "/api/demos", tag="checked")["total"] == 2

    page.select_option("#download-format", "npz")
    with page.expect_download() as download_info:
        page.click("#download-selected")
    data = Path(download_info.value.path()).read_bytes()
    from backend.store.formats import read_demos

    parsed = read_demos(data, "npz", "door")
    assert [p.meta["id"] for p in parsed] == sorted(d["id"] for d in uploaded["demos"])

    page.on("dialog", lambda dialog: dialog.accept())
    page.click("#delete-selected")
    page.wait_for_function("() => document.querySelector('#demos-table').dataset.total === '0'")
    assert api(dash, "/api/demos")["total"] == 28


def test_save_a_selection_as_a_dataset_and_train_on_it(page, dash):
    """The Datasets panel: the selection saved as a named version, listed with its hash; a
    run launched on it cites the version and the run page shows the dataset and hash."""
    ready(page, "/demos", dash)
    page.select_option("#demo-filters select[name=task]", "door")
    page.wait_for_function("() => Number(document.querySelector('#demos-table').dataset.rows) >= 2")
    page.check("#demos-table tbody tr:nth-child(1) input[type=checkbox]")
    page.check("#demos-table tbody tr:nth-child(2) input[type=checkbox]")
    page.fill("#dataset-name", "browser-door-two")
    page.fill("#dataset-description", "two takes")
    page.click("#dataset-save")
    page.wait_for_selector("text=as dataset browser-door-two@1", timeout=30_000)
    stored = api(dash, "/api/datasets/browser-door-two")
    assert stored["demos"] == 2 and stored["description"] == "two takes"
    row = page.locator('#datasets-table tr[data-reference="browser-door-two@1"]')
    assert stored["content_hash"][:12] in row.inner_text()
    # The version downloads as a LeRobot dataset too: the v3.0 folder, zipped.
    with page.expect_download(timeout=120_000) as download_info:
        # The server draws the video first (seconds): the click itself does not wait for it.
        row.locator("a", has_text="LeRobot").click(no_wait_after=True)
    with zipfile.ZipFile(download_info.value.path()) as archive:
        names = archive.namelist()
        info = json.loads(archive.read(next(n for n in names if n.endswith("meta/info.json"))))
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2
    assert any(n.endswith(".mp4") for n in names) and any(n.endswith(".parquet") for n in names)
    page.select_option("#train-preset", "BC")
    row.locator("button").click()
    page.wait_for_selector(".launched-run", timeout=30_000)
    run_id = int(page.get_attribute(".launched-run", "href").rsplit("/", 1)[-1])
    run = api(dash, f"/api/runs/{run_id}")
    assert run["demo_selector"] == "dataset:browser-door-two@1" and run["demo_ids"] == stored["demo_ids"]
    ready(page, f"/runs/{run_id}", dash)
    page.wait_for_selector("#run-dataset", timeout=30_000)
    assert stored["content_hash"][:16] in page.inner_text("#run-dataset")
    with dash.client(dash.researcher_token) as client:
        client.post(f"/api/runs/{run_id}/cancel")


def test_review_a_demo_with_the_keyboard_label_rate_and_trim_it(page, dash):
    """On a demo's page: its quality verdict, s / f / 1-5 label and rate it (kept in its
    history), the trim form keeps a part as a new demo, j goes to the next demo of the task."""
    relocate = api(dash, "/api/demos", task="relocate", order_by="id")["demos"]
    first, second = relocate[0], relocate[1]
    ready(page, f"/demos/{first['id']}", dash)
    assert first["quality"]["verdict"] in page.inner_text("#demo-verdict")
    page.evaluate("() => document.activeElement && document.activeElement.blur()")
    page.keyboard.press("f")
    page.wait_for_selector("text=Labelled demo", timeout=30_000)
    page.keyboard.press("3")
    page.wait_for_function("() => /rating: 3/.test(document.querySelector('#demo-label').textContent)",
                           timeout=30_000)
    labelled = api(dash, f"/api/demos/{first['id']}")
    assert (labelled["success"], labelled["rating"]) == (False, 3)
    changes = [h["change"] for h in api(dash, f"/api/demos/{first['id']}/history")]
    assert {"success": [first["success"], False]} in changes and {"rating": [None, 3]} in changes
    page.fill("#demo-trim input[name=stop]", "120")
    page.click("#demo-trim button[type=submit]")
    page.wait_for_selector(".trimmed-demo", timeout=30_000)
    trimmed = api(dash, f"/api/demos/{page.get_attribute('.trimmed-demo', 'href').rsplit('/', 1)[-1]}")
    assert trimmed["length"] == 120 and trimmed["extra"]["trimmed_from"]["demo_id"] == first["id"]
    page.evaluate("() => document.activeElement && document.activeElement.blur()")
    page.keyboard.press("j")
    page.wait_for_url(f"**/demos/{second['id']}", timeout=30_000)
    with dash.client(dash.researcher_token) as client:  # leave the shared demos as they were
        client.patch(f"/api/demos/{first['id']}", json={"success": bool(first["success"])})
        client.delete(f"/api/demos/{trimmed['id']}")


# ====================================================================== experiments
def test_launch_an_experiment_from_the_form_and_read_its_report(page, dash):
    """A 2-variant × 2-seed BC experiment (the second variant on seeds of its own) pasted
    into the Experiments page: a bad one is refused naming the field; the good one's report fills its table and bands as the worker
    runs it; the table downloads as CSV."""
    spec = {"name": "browser sweep", "tasks": ["door"], "seeds": [0, 1], "demos": "ids:1,2",
            "iterations": 2, "config": {"eval_episodes": 1},
            "variants": [{"name": "lr 1e-3", "preset": "BC"},
                         {"name": "lr 1e-2", "preset": "BC", "config": {"lr": 0.01},
                          "seeds": [1, 2]}]}
    ready(page, "/experiments", dash)
    page.expected_failures.append("/api/experiments")  # the refused launch's 422
    bad = {**spec, "variants": [spec["variants"][0], {"name": "x", "preset": "BC", "config": {"lr": -1}}]}
    page.fill("#experiment-spec", json.dumps(bad))
    page.click("#experiment-submit")
    page.wait_for_selector(".flash-error", timeout=30_000)
    assert "variants.1.config.lr" in page.text_content(".flash-error")
    assert api(dash, "/api/experiments") == []

    page.fill("#experiment-spec", json.dumps(spec))
    page.click("#experiment-check")
    page.wait_for_function("() => document.querySelector('#experiment-plan').textContent.startsWith('valid: 4 runs')")
    page.click("#experiment-submit")
    page.wait_for_url("**/experiments/*", timeout=30_000)
    experiment_id = int(page.url.rstrip("/").split("/")[-1])
    page.wait_for_selector("body[data-finished='1']", timeout=240_000)
    report = api(dash, f"/api/experiments/{experiment_id}/report")
    assert report["experiment"]["status_counts"] == {"succeeded": 4}
    assert [[r["seed"] for r in g["runs"]] for g in report["groups"]] == [[0, 1], [1, 2]]
    assert "seeds 0, 1; lr 1e-2: 1, 2 ·" in page.text_content("#experiment-head")
    cells = page.eval_on_selector_all("#experiment-table tbody tr td[data-col='runs'] .counts", "tds => tds.map(t => t.textContent)")
    assert cells == ["2/2", "2/2"]
    links = page.eval_on_selector_all("#experiment-table tbody tr",
                                      "trs => trs.map(tr => [...tr.querySelectorAll('td[data-col=runs] a')].map(a => a.getAttribute('href')))")
    assert links == [[f"/runs/{r['id']}" for r in g["runs"]] for g in report["groups"]]
    finals = page.eval_on_selector_all("#experiment-table tbody tr td[data-col='final']", "tds => tds.map(t => t.textContent)")
    assert all(text.endswith("(n=2)") for text in finals)
    plotted = traces(page, "experiment")
    for group in report["groups"]:
        mine = [t for t in plotted if t["meta"]["group"] == f"{group['variant']}|door"]
        (mean,) = [t for t in mine if t["meta"]["role"] == "mean"]
        (band,) = [t for t in mine if t["meta"]["role"] == "band"]
        curve = group["curves"]
        assert "(N=2)" in mean["name"] and band["fill"] == "toself"
        assert mean["x"] == curve["iteration"] == [1, 2]
        assert mean["y"] == pytest.approx(curve["success_rate_mean"])
        upper = [m + s for m, s in zip(curve["success_rate_mean"], curve["success_rate_std"], strict=True)]
        assert band["y"][:2] == pytest.approx(upper)
    keys = page.eval_on_selector_all("#experiment-diff tbody tr[data-key]", "rows => rows.map(r => r.dataset.key)")
    assert keys == ["lr"]
    with page.expect_download() as download_info:
        page.click("#download-csv")
    rows = list(csv.DictReader(io.StringIO(Path(download_info.value.path()).read_text())))
    assert [(r["variant"], r["succeeded"], r["final_success_n"]) for r in rows] == [
        ("lr 1e-3", "2", "2"), ("lr 1e-2", "2", "2")]
    # The shareable report: downloaded, opened from disk in a browser with no network at all,
    # its two figures drawn and its tables there.
    with page.expect_download() as download_info:
        page.click("#download-html")
    shared = Path(download_info.value.path()).with_suffix(".html")
    shared.write_bytes(Path(download_info.value.path()).read_bytes())
    offline = page.context.browser.new_context(offline=True)
    try:
        local = offline.new_page()
        local.goto(shared.as_uri())
        local.wait_for_function("() => document.querySelectorAll('.js-plotly-plot .main-svg').length >= 2",
                                timeout=60_000)
        text = local.inner_text("body")
        assert "lr 1e-3" in text and "Configuration differences" in text and "lr" in text
    finally:
        offline.close()


def test_train_from_scratch_on_a_learned_reward_from_the_run_page(page, dash):
    assert wait_run(dash, dash.airl)["status"] == "succeeded"
    ready(page, f"/runs/{dash.airl}", dash)
    offered = page.eval_on_selector_all("#fixed-reward-iteration option", "os => os.map(o => o.value)")
    checkpoints = api(dash, f"/api/runs/{dash.airl}/fixed-reward")["reward_iterations"]
    assert offered == [str(i) for i in reversed(checkpoints)] and len(offered) >= 2
    page.fill("#fixed-reward-seeds", "3, x")  # refused in the page, nothing queued
    before = api(dash, "/api/runs?limit=1000")["count"]
    page.click("#fixed-reward-run")
    page.wait_for_selector("text=got \"3, x\"", timeout=30_000)
    assert api(dash, "/api/runs?limit=1000")["count"] == before
    page.select_option("#fixed-reward-iteration", offered[1])  # an earlier checkpoint
    page.fill("#fixed-reward-seeds", "3")
    page.click("#fixed-reward-run")
    page.wait_for_function(f"() => location.pathname !== '/runs/{dash.airl}'", timeout=30_000)
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    new_id = int(page.url.rstrip("/").split("/")[-1])
    assert new_id != dash.airl
    page.wait_for_selector("#reward-of", timeout=30_000)
    assert f"run #{dash.airl}" in page.text_content("#reward-of")
    record = api(dash, f"/api/runs/{new_id}")
    assert record["algo"] == "npg" and record["reward_of"]["run_id"] == dash.airl
    assert record["task_overrides"] == {"horizon": 30} and record["iterations"] == 10
    assert record["seed"] == 3 and record["reward_of"]["iteration"] == int(offered[1])
    shown = page.text_content("#table-5-1")  # its figure so far, or that it has none yet
    assert shown == "— (no iteration yet)" or re.fullmatch(
        r"-?[\d.]+ over \d+ iterations \(best mean return -?[\d.]+\)", shown), shown
    with dash.client(dash.researcher_token) as client:  # free the worker for later tests
        assert client.post(f"/api/runs/{new_id}/cancel").status_code == 200
