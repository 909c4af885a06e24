"""Hostile input, second round: numbers beyond what floats and SQLite hold, NaN anywhere in
JSON, CSV cells a spreadsheet would run, quotas on recorded runs and studio sessions, error
bodies that mirror their input, repeated query parameters.

Each test here failed before its fix (a 500 or a dropped connection, an accepted NaN, a
formula written verbatim, an unlimited create, a megabyte echoed back, the last value
winning).
"""

from __future__ import annotations

import csv
import io
import json

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.api.strict import StrictRoute
from backend.core.config import Settings
from backend.core.csv_table import csv_cell, csv_text
from backend.core.strict_json import StrictJSONError, strict_loads
from backend.store import RunSpec
from tests.helpers.data import door_database, role_tokens


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """(client, store, tokens) on a database with three door demos, quota 3 runs per token."""
    db = tmp_path_factory.mktemp("limits") / "limits.sqlite"
    store = door_database(db, keep=3)
    tokens = role_tokens(store)
    settings = Settings(db=db, auth=True, workers=0, max_queued_runs_per_token=3,
                        max_studio_sessions_per_token=2)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client, store, tokens
    store.close()


def recorded(client, token: str, **extra):
    response = client.post("/api/runs/record", headers=bearer(token), json={
        "task": "door", "algo": "script", "iterations": 3, **extra})
    return response


# ====================================================================== numbers
OUT_OF_RANGE = {
    "integer 10^400": f'{{"metrics": [{{"iteration": 1, "x": {10**400}}}]}}',
    "float 1e309": '{"metrics": [{"iteration": 1, "x": 1e309}]}',
    "iteration 2^63": f'{{"metrics": [{{"iteration": {2**63}}}]}}',
    "iteration 2^64 + 1": f'{{"metrics": [{{"iteration": {2**64 + 1}}}]}}',
    "NaN": '{"metrics": [{"iteration": 1, "x": NaN}]}',
    "-Infinity": '{"metrics": [{"iteration": 1, "x": -Infinity}]}',
}


@pytest.mark.parametrize("case", list(OUT_OF_RANGE))
def test_numbers_json_or_sqlite_cannot_hold_get_a_422_naming_them(env, case):
    client, store, tokens = env
    created = recorded(client, tokens["admin"])
    assert created.status_code == 201, created.text
    run_id, key = created.json()["run"]["id"], created.json()["run_key"]
    response = client.post(f"/api/runs/{run_id}/record/metrics", content=OUT_OF_RANGE[case],
                           headers={**bearer(tokens["admin"]), "X-Run-Key": key,
                                    "Content-Type": "application/json"})
    assert response.status_code == 422, (case, response.status_code, response.text)
    error = response.json()["detail"][0]
    named = {"integer 10^400": "integer 1000", "float 1e309": "1.8e308",
             "iteration 2^63": str(2**63), "iteration 2^64 + 1": str(2**64 + 1),
             "NaN": "NaN", "-Infinity": "infinite"}[case]
    assert named in error["msg"], error
    field = "x" if "x" in OUT_OF_RANGE[case] else "iteration"
    assert error["loc"] == ["body", "metrics", 0, field], error  # where it stood
    assert store.runs.metrics(run_id) == []  # nothing of it stored
    client.post(f"/api/runs/{run_id}/record/end", json={"status": "cancelled"},
                headers={**bearer(tokens["admin"]), "X-Run-Key": key})


def test_the_largest_sqlite_integer_still_passes_and_one_more_does_not():
    assert strict_loads(str(2**63 - 1)) == 2**63 - 1
    assert strict_loads(str(-(2**63))) == -(2**63)
    assert strict_loads("1.7976931348623157e308") == 1.7976931348623157e308
    for text in (str(2**63), str(-(2**63) - 1), "1e309", "NaN", "Infinity", "1" * 5000):
        with pytest.raises(StrictJSONError):
            strict_loads(text)
    with pytest.raises(StrictJSONError) as caught:
        strict_loads('{"a": [1, {"b": NaN}]}')
    assert caught.value.path == ("a", 1, "b")


def test_a_nan_in_an_experiment_is_refused_and_no_response_holds_one(env, tmp_path, monkeypatch):
    client, store, tokens = env
    experiment = {"name": "nan figure", "tasks": ["door"], "seeds": [1], "demos": "ids:1",
                  "iterations": 1, "variants": [{"name": "bc", "preset": "BC",
                                                 "thesis": {"door": 0.5}}]}
    text = json.dumps(experiment).replace("0.5", "NaN")
    response = client.post("/api/experiments?dry_run=true", content=text,
                           headers={**bearer(tokens["researcher"]), "Content-Type": "application/json"})
    assert response.status_code == 422 and "NaN" in response.text, response.text
    # A shipped experiment file with a NaN is skipped (named in the log), not offered.
    folder = tmp_path / "experiments"
    folder.mkdir()
    (folder / "bad.json").write_text(text)
    (folder / "good.json").write_text(json.dumps(experiment))
    monkeypatch.setenv("DEXSTUDIO_EXPERIMENTS", str(folder))
    files = client.get("/api/experiments/files", headers=bearer(tokens["researcher"]))
    assert files.status_code == 200 and [f["file"] for f in files.json()] == ["good.json"]
    # A NaN stored before these checks existed (written straight into the table) comes back
    # as null, not as a 500 for the whole response.
    run_id = store.runs.create_many([RunSpec(algo="bc", task="door", config={}, seed=0,
                                             demo_ids=[1], iterations=1, group_id="nan")])[0]
    with store.database.write() as db:
        db.conn.execute("INSERT INTO run_metrics (run_id, iteration, data, created_at) "
                        "VALUES (?, 1, ?, 0)", [run_id, '{"success_rate": NaN}'])
    metrics = client.get(f"/api/runs/{run_id}/metrics", headers=bearer(tokens["researcher"]))
    assert metrics.status_code == 200, metrics.text
    assert "NaN" not in metrics.text
    store.runs.request_cancel(run_id)


# ====================================================================== CSV
def test_csv_cells_a_spreadsheet_would_run_are_neutralised_numbers_stay_numbers():
    for formula in ("=HYPERLINK(\"http://x\")", "+1+1", "-2+3", "@SUM(A1)", "\tx", "\rx"):
        assert csv_cell(formula) == "'" + formula
    for plain in (-0.5, 3, "-0.5", "+2", "1e-3", "variant a", ""):
        assert csv_cell(plain) == plain
    text = csv_text(["name", "value"], [{"name": "=1+1", "value": -1.5}, {"name": None}])
    assert text.endswith("\r\n")
    assert list(csv.reader(io.StringIO(text, newline=""))) == [["name", "value"], ["'=1+1", "-1.5"],
                                                   ["", ""]]


def test_report_and_metrics_csvs_write_no_formula(env):
    client, store, tokens = env
    experiment = {"name": "=HYPERLINK(\"http://evil\",\"x\")", "tasks": ["door"], "seeds": [1],
                  "demos": "ids:1", "iterations": 1,
                  "variants": [{"name": "@SUM(1+1)", "preset": "BC", "config": {"epochs": 1}}]}
    launched = client.post("/api/experiments", json=experiment, headers=bearer(tokens["researcher"]))
    assert launched.status_code == 201, launched.text
    experiment_id = launched.json()["id"]
    report = client.get(f"/api/experiments/{experiment_id}/report", params={"format": "csv"},
                        headers=bearer(tokens["researcher"]))
    assert report.status_code == 200
    cells = [c for row in csv.reader(io.StringIO(report.text, newline="")) for c in row]
    assert "'@SUM(1+1)" in cells and not any(c.startswith(("=", "@", "+")) for c in cells)
    for run in store.runs.list(status="queued"):
        store.runs.request_cancel(run.id)
    # Metrics CSV: a metric value is a number; a recorded run's text cannot reach it, but the
    # header (metric names) goes through the same writer.
    created = recorded(client, tokens["admin"])
    run_id, key = created.json()["run"]["id"], created.json()["run_key"]
    client.post(f"/api/runs/{run_id}/record/metrics", json={"metrics": [
        {"iteration": 1, "loss": -0.25}]}, headers={**bearer(tokens["admin"]), "X-Run-Key": key})
    text = client.get(f"/api/runs/{run_id}/metrics", params={"format": "csv"},
                      headers=bearer(tokens["admin"])).text
    assert list(csv.reader(io.StringIO(text, newline="")))[1] == ["1", "-0.25"]  # a negative number stays one
    client.post(f"/api/runs/{run_id}/record/end", json={"status": "cancelled"},
                headers={**bearer(tokens["admin"]), "X-Run-Key": key})


# ====================================================================== quotas
def test_recorded_runs_count_against_the_per_token_quota(env):
    client, store, tokens = env
    token = tokens["researcher"]
    owner = "t-researcher"
    held = []
    while store.runs.count_active(owner) < 3:
        response = recorded(client, token)
        assert response.status_code == 201, response.text
        held.append(response.json())
    over = recorded(client, token)
    assert over.status_code == 422, over.text
    error = over.json()["detail"][0]
    assert error["type"] == "limit_exceeded" and "at most 3" in error["msg"]
    assert store.runs.count_active(owner) == 3
    # Ending one frees its slot.
    first = held[0]
    client.post(f"/api/runs/{first['run']['id']}/record/end", json={"status": "succeeded"},
                headers={**bearer(token), "X-Run-Key": first["run_key"]})
    again = recorded(client, token)
    assert again.status_code == 201
    for item in [*held[1:], again.json()]:
        client.post(f"/api/runs/{item['run']['id']}/record/end", json={"status": "cancelled"},
                    headers={**bearer(token), "X-Run-Key": item["run_key"]})


def test_studio_sessions_are_capped_per_token(env):
    client, _, tokens = env
    mine = [client.post("/api/studio/sessions", json={"input_source": "teleop"},
                        headers=bearer(tokens["demonstrator"])) for _ in range(3)]
    assert [r.status_code for r in mine] == [201, 201, 429], [r.text for r in mine]
    assert "max_studio_sessions_per_token" in mine[2].json()["detail"]
    other = client.post("/api/studio/sessions", json={"input_source": "teleop"},
                        headers=bearer(tokens["admin"]))
    assert other.status_code == 201  # another token still may
    for response, token in ((mine[0], "demonstrator"), (mine[1], "demonstrator"), (other, "admin")):
        client.delete(f"/api/studio/sessions/{response.json()['id']}", headers=bearer(tokens[token]))


# ====================================================================== echoes, repeats
def test_errors_do_not_mirror_a_huge_input(env):
    client, _, tokens = env
    selector = client.post("/api/runs?", json={"preset": "BC", "task": "door",
                                               "demos": "tag:" + "x" * 1_000_000},
                           headers=bearer(tokens["researcher"]))
    assert selector.status_code == 422 and len(selector.content) < 5_000, len(selector.content)
    keys = client.post("/api/runs", json={"preset": "BC", "task": "door", "demos": "ids:1",
                                          "config": {f"k{i}": 1 for i in range(200_000)}},
                       headers=bearer(tokens["researcher"]))
    assert keys.status_code == 422 and len(keys.content) < 5_000, len(keys.content)
    assert "k0" in keys.text and "characters in all" in keys.text


def test_a_scalar_query_parameter_given_twice_is_refused(env):
    client, store, tokens = env
    experiment = {"name": "twice", "tasks": ["door"], "seeds": [1], "demos": "ids:1",
                  "iterations": 1, "variants": [{"name": "bc", "preset": "BC"}]}
    before = len(store.runs.list())
    response = client.post("/api/experiments?dry_run=true&dry_run=false", json=experiment,
                           headers=bearer(tokens["researcher"]))
    assert response.status_code == 422, response.text
    error = response.json()["detail"][0]
    assert error["loc"] == ["query", "dry_run"] and "2 times" in error["msg"]
    assert len(store.runs.list()) == before  # nothing launched
    assert client.get("/api/runs?limit=5&limit=6", headers=bearer(tokens["researcher"])
                      ).status_code == 422
    assert client.get("/api/runs?limit=5", headers=bearer(tokens["researcher"])).status_code == 200


def test_every_route_applies_the_input_rules(tmp_path):
    app = create_app(Settings(db=tmp_path / "r.sqlite", auth=True, workers=0))

    def walk(routes):  # FastAPI keeps included routers as wrappers of the original router
        for route in routes:
            inner = getattr(route, "original_router", None)
            yield from walk(inner.routes) if inner is not None else [route]

    routes = [r for r in walk(app.routes) if isinstance(r, APIRoute)]
    assert len(routes) > 50
    assert routes and all(isinstance(r, StrictRoute) for r in routes), \
        [r.path for r in routes if not isinstance(r, StrictRoute)]
