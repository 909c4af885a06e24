"""Runs through the real HTTP API and real worker processes: launch, live events, policy
download and evaluation; SIGKILL and resume; cancel; SIGTERM; exclusive execution."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.server import Server, WorkerProcess, dexstudio, last_json, make_token, wait_for

pytestmark = pytest.mark.server  # CLI, server and worker subprocesses

TINY = {"iterations": 3, "trajectories": 4, "eval_episodes": 2, "checkpoint_every": 1}
# The helpers' 3 s lease makes a SIGKILLed worker's run claimable soon; where a test checks
# that live workers never take each other's runs, a worker starved for 3 s on a loaded machine
# (it happened beside four learning jobs) must not count as dead.
PATIENT_LEASE = {"DEXSTUDIO_LEASE_SECONDS": "20"}
SHORT = {"horizon": 40}


@pytest.fixture
def door_db(tmp_path):
    db = tmp_path / "jobs.sqlite"
    dexstudio("demos", "import", str(require_shared(DOOR_DEMOS)), "--task", "door", db=db)
    return db


def launch(client, **body) -> list[dict]:
    response = client.post("/api/runs", json=body)
    assert response.status_code == 201, response.text
    return response.json()["runs"]


def follow_events(client, run_id: int, timeout: float = 180) -> tuple[list[dict], list[str]]:
    metrics, statuses = [], []
    with client.stream("GET", f"/api/runs/{run_id}/events", timeout=timeout) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                data = json.loads(line[6:])
                if event == "metric":
                    metrics.append(data)
                elif event == "status":
                    statuses.append(data["status"])
                elif event == "end":
                    break
    return metrics, statuses


def test_dapg_two_seeds_end_to_end(door_db, tmp_path):
    server = Server(door_db, workers=1).wait_ready()
    try:
        with server.client() as client:
            runs = launch(client, algo="dapg", task="door", seeds=[0, 1], config=TINY,
                          task_overrides=SHORT)
            assert [r["seed"] for r in runs] == [0, 1]
            assert runs[0]["group_id"] == runs[1]["group_id"]
            assert runs[0]["demo_ids"] == list(range(1, 26))  # resolved at launch
            metrics, statuses = follow_events(client, runs[0]["id"])
            assert [m["iteration"] for m in metrics] == [1, 2, 3]
            assert statuses[-1] == "succeeded" and "running" in statuses
            for key in ("success_rate", "return_mean", "entropy", "kl", "samples", "wall_time_s"):
                assert metrics[-1][key] is not None, key
            wait_for(lambda: client.get(f"/api/runs/{runs[1]['id']}").json()["status"] == "succeeded",
                     what="second seed")
            group = client.get("/api/runs", params={"group": runs[0]["group_id"]}).json()
            assert group["count"] == 2
            csv = client.get(f"/api/runs/{runs[0]['id']}/metrics", params={"format": "csv"}).text
            assert csv.splitlines()[0].startswith("iteration,") and len(csv.splitlines()) == 4
            policy = client.get(f"/api/runs/{runs[0]['id']}/policy")
            assert policy.status_code == 200
            path = tmp_path / "policy.pt"
            path.write_bytes(policy.content)
            evaluation = last_json(dexstudio("eval", str(path), "--task", "door", "--episodes", "2",
                                             db=door_db))
            assert 0.0 <= evaluation["success_rate"] <= 1.0
            script = client.get(f"/api/runs/{runs[0]['id']}/policy",
                                params={"format": "torchscript", "which": "best"})
            ts_path = tmp_path / "policy.ts"
            ts_path.write_bytes(script.content)
            module = torch.jit.load(str(ts_path))
            assert module(torch.zeros(1, 39)).shape == (1, 28)
            names = {(p["run_id"], p["which"]) for p in client.get("/api/policies").json()}
            assert {(runs[0]["id"], "final"), (runs[0]["id"], "best")} <= names
    finally:
        server.stop()


def test_bad_launches_queue_nothing(door_db):
    server = Server(door_db).wait_ready()
    try:
        with server.client() as client:
            cases = [
                ({"algo": "dapg", "task": "door", "config": {"step_size": -1}}, ["body", "config", "step_size"]),
                ({"algo": "dapg", "task": "door", "config": {"stepsize": 1}}, ["body", "config", "stepsize"]),
                ({"algo": "ppo", "task": "door"}, ["body", "algo"]),
                ({"algo": "dapg", "task": "juggle"}, ["body", "task"]),
                ({"algo": "dapg", "task": "door", "demos": "tag:nothing"}, ["body", "demos"]),
                ({"algo": "dapg", "task": "relocate"}, ["body", "demos"]),
                ({"preset": "AIRL + nothing", "task": "door"}, ["body", "preset"]),
                ({"algo": "dapg", "task": "door", "task_overrides": {"horizon": 0}}, ["body", "task_overrides"]),
            ]
            for body, loc in cases:
                response = client.post("/api/runs", json=body)
                assert response.status_code == 422, (body, response.text)
                assert response.json()["detail"][0]["loc"] == loc, (body, response.json())
            assert client.get("/api/runs").json()["count"] == 0
    finally:
        server.stop()


def _metrics(client, run_id):
    return client.get(f"/api/runs/{run_id}/metrics").json()["metrics"]


def test_sigkilled_worker_run_resumes_without_gaps_or_duplicates(door_db):
    server = Server(door_db, workers=0).wait_ready()
    config = {**TINY, "iterations": 12, "checkpoint_every": 3}
    first = second = None
    try:
        with server.client() as client:
            (run,) = launch(client, algo="dapg", task="door", seeds=[3], config=config,
                            task_overrides=SHORT)
            first = WorkerProcess(door_db)
            wait_for(lambda: client.get(f"/api/runs/{run['id']}").json()["iteration"] >= 4,
                     what="iteration 4")
            first.kill()  # SIGKILL mid-run: no chance to release the lease
            state = client.get(f"/api/runs/{run['id']}").json()
            assert state["status"] == "running" and state["checkpoint_iteration"] >= 3
            second = WorkerProcess(door_db)
            wait_for(lambda: client.get(f"/api/runs/{run['id']}").json()["status"] == "succeeded",
                     timeout=240, what="resumed run to finish")
            final = client.get(f"/api/runs/{run['id']}").json()
            assert final["attempts"] == 2
            resumed = _metrics(client, run["id"])
            assert [m["iteration"] for m in resumed] == list(range(1, 13))
            logs = client.get(f"/api/runs/{run['id']}/logs").json()
            assert any("resumes from iteration" in line["message"] for line in logs)
            # The same seed without interruption gives the same numbers (wall time aside).
            (again,) = launch(client, algo="dapg", task="door", seeds=[3], config=config,
                              task_overrides=SHORT)
            wait_for(lambda: client.get(f"/api/runs/{again['id']}").json()["status"] == "succeeded",
                     timeout=240, what="uninterrupted run")
            reference = _metrics(client, again["id"])
            for a, b in zip(resumed, reference, strict=True):
                for key in ("success_rate", "return_mean", "kl", "entropy", "samples"):
                    assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), (a["iteration"], key)
    finally:
        for w in (first, second):
            if w is not None:
                w.stop()
        server.stop()


def test_cancel_stops_within_an_iteration_and_keeps_metrics(door_db):
    server = Server(door_db, workers=1).wait_ready()
    try:
        with server.client() as client:
            (run,) = launch(client, algo="dapg", task="door", config={**TINY, "iterations": 200},
                            task_overrides=SHORT)
            wait_for(lambda: client.get(f"/api/runs/{run['id']}").json()["iteration"] >= 2,
                     what="two iterations")
            at_cancel = client.post(f"/api/runs/{run['id']}/cancel").json()["iteration"]
            wait_for(lambda: client.get(f"/api/runs/{run['id']}").json()["status"] == "cancelled",
                     timeout=30, what="cancellation")
            kept = _metrics(client, run["id"])
            assert at_cancel <= len(kept) <= at_cancel + 2  # stopped within one iteration
            assert [m["iteration"] for m in kept] == list(range(1, len(kept) + 1))
            assert client.post(f"/api/runs/{run['id']}/cancel").status_code == 409
            assert client.delete(f"/api/runs/{run['id']}").status_code == 204
            assert client.get(f"/api/runs/{run['id']}").status_code == 404
    finally:
        server.stop()


def test_sigterm_requeues_and_workers_never_share_runs(door_db):
    token = make_token(door_db)
    server = Server(door_db, workers=0).wait_ready()
    workers = []
    try:
        with server.client(token) as client:
            (long_run,) = launch(client, algo="dapg", task="door",
                                 config={**TINY, "iterations": 200}, task_overrides=SHORT)
            worker = WorkerProcess(door_db, extra_env=PATIENT_LEASE)
            workers.append(worker)
            wait_for(lambda: client.get(f"/api/runs/{long_run['id']}").json()["iteration"] >= 1,
                     what="first iteration")
            assert worker.terminate() == 0  # clean exit on SIGTERM
            state = client.get(f"/api/runs/{long_run['id']}").json()
            assert state["status"] == "queued" and state["worker_id"] is None
            client.post(f"/api/runs/{long_run['id']}/cancel")
            runs = launch(client, preset="BC", task="door", seeds=[0, 1, 2, 3],
                          config={"epochs": 2, "eval_episodes": 1}, task_overrides=SHORT)
            workers += [WorkerProcess(door_db, extra_env=PATIENT_LEASE),
                        WorkerProcess(door_db, extra_env=PATIENT_LEASE)]
            ids = [r["id"] for r in runs]
            wait_for(lambda: all(client.get(f"/api/runs/{i}").json()["status"] == "succeeded"
                                 for i in ids), timeout=240, what="four BC runs")
            finished = [client.get(f"/api/runs/{i}").json() for i in ids]
            assert all(r["attempts"] == 1 for r in finished)  # never claimed twice
            assert len({r["worker_id"] for r in finished}) >= 1
            for i in ids:
                assert [m["iteration"] for m in _metrics(client, i)] == [1, 2]
    finally:
        for w in workers:
            w.stop()
        server.stop()


def test_downloaded_policy_is_plain_torch(door_db, tmp_path):
    """A downloaded state-dict policy loads with torch alone (weights_only) and acts."""
    server = Server(door_db, workers=1).wait_ready()
    try:
        with server.client() as client:
            (run,) = launch(client, preset="BC", task="door", config={"epochs": 1, "eval_episodes": 1})
            wait_for(lambda: client.get(f"/api/runs/{run['id']}").json()["status"] == "succeeded",
                     what="BC run")
            data = client.get(f"/api/policies/{run['id']}/download").content
    finally:
        server.stop()
    path = tmp_path / "bc.pt"
    path.write_bytes(data)
    blob = torch.load(path, weights_only=True)
    assert blob["architecture"]["obs_dim"] == 39 and blob["task"] == "door"
    assert np.isfinite(blob["state_dict"]["log_std"].numpy()).all()
