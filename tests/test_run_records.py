"""Runs recorded outside the workers — a researcher's own script through `backend.client`,
and `dexstudio train` in the foreground — and run tags, notes and search.

The store's fencing and expiry, the REST routes' validation (TestClient, auth on), the client
against a real `dexstudio serve` over HTTP, and the CLI writing the same run record the
dashboard reads.
"""

from __future__ import annotations

import io
import json

import pytest
import torch
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main as dexstudio
from backend.client import Client, ClientError
from backend.core.config import Settings
from backend.learn.export import policy_to_dict
from backend.learn.networks import GaussianMLPPolicy
from backend.store import LeaseLost, RunSpec, Store
from backend.store.demos import DemoValidationError
from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.server import Server, make_token


def spec(**extra) -> RunSpec:
    values = {"algo": "my-sac", "task": "relocate", "config": {}, "seed": 0, "demo_ids": [],
              "iterations": 3, "group_id": "g"}
    return RunSpec(**{**values, **extra})


def policy_file(obs_dim: int = 39, act_dim: int = 30) -> bytes:
    buffer = io.BytesIO()
    torch.save(policy_to_dict(GaussianMLPPolicy(obs_dim, act_dim, (8, 8)), task="relocate"),
               buffer)
    return buffer.getvalue()


# ----------------------------------------------------------------------------- store
def test_recorded_run_is_fenced_never_claimed_and_fails_when_its_client_goes_quiet(tmp_path):
    store = Store.open(tmp_path / "s.sqlite")
    run_id = store.runs.create_recorded(spec(), "client-a", lease_seconds=30)
    record = store.runs.get(run_id)
    assert (record.status, record.backend, record.worker_id) == ("running", "external", "client-a")
    store.runs.add_metrics(run_id, "client-a", 1, {"iteration": 1, "success_rate": 0.5}, 30)
    with pytest.raises(LeaseLost):
        store.runs.add_metrics(run_id, "client-b", 2, {"iteration": 2}, 30)
    # A worker never takes it, even once its lease has run out: it fails instead.
    assert store.runs.claim("worker", 30, backends=("any", "local", "ray", "external")) is None
    assert store.runs.get(run_id).status == "running"
    assert store.runs.claim("worker", 30, now=record.lease_expires_at + 1) is None
    failed = store.runs.get(run_id)
    assert failed.status == "failed" and "stopped reporting" in failed.error
    assert store.runs.metrics(run_id) == [{"iteration": 1, "success_rate": 0.5}]
    store.close()


def test_run_tags_notes_and_search(tmp_path):
    store = Store.open(tmp_path / "s.sqlite")
    a, b = store.runs.create_many([spec(name="sac 100%_done", tags=["baseline"]),
                                   spec(name="SAC tuned", tags=["tuned", "x"])])
    assert [r.id for r in store.runs.list(tag="baseline")] == [a]
    assert {r.id for r in store.runs.list(search="sac")} == {a, b}  # case-insensitive
    assert [r.id for r in store.runs.list(search="100%_")] == [a]  # % and _ are literal
    assert store.runs.list(search="0%d") == []
    updated = store.runs.update_info(b, tags=["baseline"], notes="lr 3e-4", name="renamed")
    assert (updated.tags, updated.notes, updated.name) == (["baseline"], "lr 3e-4", "renamed")
    assert {r.id for r in store.runs.list(tag="baseline")} == {a, b}
    with pytest.raises(DemoValidationError, match="bad tag 'a,b'"):
        store.runs.update_info(a, tags=["a,b"])
    assert store.runs.get(a).tags == ["baseline"]  # nothing changed by the refused update
    store.close()


# ----------------------------------------------------------------------------- REST
@pytest.fixture(scope="module")
def api(tmp_path_factory):
    db = tmp_path_factory.mktemp("records") / "api.sqlite"
    store = Store.open(db)
    token = store.tokens.create("t-researcher", "researcher")[0]
    with TestClient(create_app(Settings(db=db, auth=True, workers=0))) as client:
        client.headers["Authorization"] = f"Bearer {token}"
        yield client, store
    store.close()


def start(client, **extra) -> tuple[int, dict]:
    response = client.post("/api/runs/record", json={
        "task": "relocate", "algo": "my-sac", "iterations": 3, "tags": ["mine"], **extra})
    assert response.status_code == 201, response.text
    body = response.json()
    return body["run"]["id"], {"X-Run-Key": body["run_key"]}


def test_rest_recording_validates_every_write_and_names_the_bad_value(api):
    client, store = api
    for bad, field in (({"task": "kitchen"}, "task"), ({"algo": "sac; drop"}, "algo"),
                       ({"demo_ids": [999]}, "demo_ids"), ({"tags": ["a,b"]}, "tags")):
        response = client.post("/api/runs/record",
                               json={"task": "relocate", "algo": "x", "iterations": 3, **bad})
        assert response.status_code == 422, (bad, response.text)
        assert field in response.text
    run_id, key = start(client)
    record = client.get(f"/api/runs/{run_id}").json()
    assert record["status"] == "running" and record["backend"] == "external"
    assert key["X-Run-Key"] not in json.dumps(record)  # the key itself is never shown again
    url = f"/api/runs/{run_id}/record/metrics"
    ok = client.post(url, headers=key, json={"metrics": [{"iteration": 1, "success_rate": 0.25},
                                                         {"iteration": 2, "loss": 0.1}]})
    assert ok.status_code == 200 and ok.json() == {"iteration": 2, "cancel_requested": False}
    for metrics, what in (([{"iteration": 2}], "not after"), ([{"iteration": 0}], "iteration"),
                          ([{"iteration": 3, "x": "high"}], "metric x"),
                          ([{"iteration": 3, "bad name": 1}], "bad metric name")):
        response = client.post(url, headers=key, json={"metrics": metrics})
        assert response.status_code == 422 and what in response.text, response.text
    wrong = client.post(url, headers={"X-Run-Key": "k" * 32}, json={"metrics": [{"iteration": 3}]})
    assert wrong.status_code == 409
    for malformed in ("short", "k" * 500):  # an authentication error, not a length message
        response = client.post(url, headers={"X-Run-Key": malformed},
                               json={"metrics": [{"iteration": 3}]})
        assert response.status_code == 409 and "does not hold" in response.text, response.text
    assert [m["iteration"] for m in store.runs.metrics(run_id)] == [1, 2]

    policy_url = f"/api/runs/{run_id}/record/policy"
    assert client.put(policy_url, headers=key, content=b"junk").status_code == 422
    small = client.put(policy_url, headers=key, content=policy_file(39, 28))
    assert small.status_code == 422 and "30" in small.text
    assert client.put(policy_url, headers=key, content=policy_file(),
                      params={"success_rate": 0.5}).status_code == 200
    ended = client.post(f"/api/runs/{run_id}/record/end", headers=key,
                        json={"status": "succeeded"})
    assert ended.status_code == 200 and ended.json()["status"] == "succeeded"
    assert client.post(url, headers=key, json={"metrics": [{"iteration": 3}]}).status_code == 409
    download = client.get(f"/api/runs/{run_id}/policy", params={"format": "torchscript"})
    assert download.status_code == 200
    module = torch.jit.load(io.BytesIO(download.content))
    assert module(torch.zeros(2, 39)).shape == (2, 30)


def test_a_recorded_velocity_control_run_takes_a_policy_of_that_mdp(api):
    client, store = api
    bad = client.post("/api/runs/record", json={"task": "relocate", "algo": "x", "iterations": 1,
                                                "task_overrides": {"control": "torque"}})
    assert bad.status_code == 422 and "control" in bad.text and "torque" in bad.text
    run_id, key = start(client, task_overrides={"control": "velocity"})
    assert store.runs.get(run_id).task_overrides == {"control": "velocity"}
    policy_url = f"/api/runs/{run_id}/record/policy"
    position = client.put(policy_url, headers=key, content=policy_file(39, 30))
    assert position.status_code == 422 and "velocity control) needs 63" in position.text
    assert client.put(policy_url, headers=key, content=policy_file(63, 30)).status_code == 200


def tiny_file_declaring_huge_layers(width: int = 12_000) -> bytes:
    """A policy file of a few KB whose architecture declares hidden sizes of `width` (a
    network built from it would need width² float64s, 1.15 GB at 12,000)."""
    data = policy_to_dict(GaussianMLPPolicy(39, 30, (8, 8)), task="relocate")
    data["architecture"]["hidden"] = [width, width]
    buffer = io.BytesIO()
    torch.save(data, buffer)
    return buffer.getvalue()


def test_a_tiny_policy_upload_declaring_huge_layers_allocates_nothing(api, monkeypatch):
    """Hostile input: the declared sizes are checked (and the key before them) before any
    network is built; before the fix the route built a 1.15 GB network from 1.5 KB."""
    import backend.learn.export as export

    built: list[dict] = []
    real = export.policy_from_architecture
    monkeypatch.setattr(export, "policy_from_architecture",
                        lambda arch: built.append(arch) or real(arch))
    client, store = api
    run_id, key = start(client)
    url = f"/api/runs/{run_id}/record/policy"
    body = tiny_file_declaring_huge_layers()
    assert len(body) < 16_000  # about 10 KB, most of it torch.save framing
    # Without the run's key: refused as a conflict before the bytes are read as a policy.
    stranger = client.put(url, headers={"X-Run-Key": "k" * 32}, content=body)
    assert stranger.status_code == 409 and "does not hold" in stranger.text
    # With it: the bad declaration is named, nothing is built.
    response = client.put(url, headers=key, content=body)
    assert response.status_code == 422, response.text
    assert "hidden" in response.text and "12000" in response.text
    # Sizes within bounds that do not match the file's own tensors: refused the same way.
    response = client.put(url, headers=key, content=tiny_file_declaring_huge_layers(64))
    assert response.status_code == 422 and "layers.0.weight" in response.text
    assert built == []
    assert store.runs.get(run_id).status == "running"  # and the run is still the script's
    assert client.put(url, headers=key, content=policy_file()).status_code == 200
    assert len(built) == 1


def test_a_file_that_is_not_a_policy_is_named_as_such_without_torch_advice(api):
    client, _ = api
    run_id, key = start(client)
    url = f"/api/runs/{run_id}/record/policy"
    buffer = io.BytesIO()
    torch.save({"model": torch.nn.Linear(2, 2)}, buffer)  # a pickled module: Python objects
    for content in (buffer.getvalue(), b"junk", b"PK\x03\x04junk"):
        response = client.put(url, headers=key, content=content)
        assert response.status_code == 422, response.text
        assert "not a DexStudio policy file" in response.text
        assert "weights_only" not in response.text


def test_rest_tags_notes_patch_and_list_filters(api):
    client, _ = api
    run_id, _ = start(client, name="filter me")
    patched = client.patch(f"/api/runs/{run_id}", json={"tags": ["paper", "fig-5.3"],
                                                        "notes": "seed sweep"})
    assert patched.status_code == 200 and patched.json()["tags"] == ["paper", "fig-5.3"]
    assert client.patch(f"/api/runs/{run_id}", json={"tags": [""]}).status_code == 422
    listed = client.get("/api/runs", params={"tag": "paper"}).json()["runs"]
    assert [r["id"] for r in listed] == [run_id] and listed[0]["notes"] == "seed sweep"
    assert [r["id"] for r in client.get("/api/runs", params={"q": "FILTER"}).json()["runs"]] \
        == [run_id]


# ----------------------------------------------------------------------------- client, HTTP
@pytest.mark.server
def test_client_records_a_run_the_dashboard_shows(tmp_path):
    db = tmp_path / "c.sqlite"
    token = make_token(db, "researcher", "script")
    server = Server(db).wait_ready()
    try:
        client = Client(server.url, token)
        policy = GaussianMLPPolicy(39, 30, (8, 8))
        with client.start_run(task="relocate", algo="my-sac", iterations=3, name="from a script",
                              config={"lr": 3e-4}, tags=["script"], notes="tried at home") as run:
            for it in (1, 2, 3):
                run.log(it, success_rate=it / 10, return_mean=100.0 * it)
            run.upload_policy(policy, success_rate=0.3)
        record = client.run(run.id)
        assert (record["status"], record["backend"], record["tags"]) == (
            "succeeded", "external", ["script"])
        assert record["last_success"] == pytest.approx(0.3) and record["config"] == {"lr": 3e-4}
        metrics = client.request("GET", f"/api/runs/{run.id}/metrics")["metrics"]
        assert [m["return_mean"] for m in metrics] == [100.0, 200.0, 300.0]
        listed = client.request("GET", "/api/policies", params={"task": "relocate"})
        assert [(p["run_id"], p["which"]) for p in listed] == [(run.id, "final")]

        # Cancel on the dashboard → the script sees it at its next log and the run ends cancelled.
        with client.start_run(task="relocate", algo="my-sac", iterations=9) as second:
            second.log(1, success_rate=0.0)
            client.request("POST", f"/api/runs/{second.id}/cancel")
            second.log(2, success_rate=0.0)
            assert second.cancel_requested
        assert client.run(second.id)["status"] == "cancelled"

        # An exception in the script's block ends the run failed, with the error.
        with pytest.raises(ZeroDivisionError), \
                client.start_run(task="relocate", algo="my-sac", iterations=9) as third:
            1 / 0  # noqa: B018
        failed = client.run(third.id)
        assert failed["status"] == "failed" and "ZeroDivisionError" in failed["error"]

        with pytest.raises(ClientError) as refused:
            client.start_run(task="kitchen", algo="x", iterations=1)
        assert refused.value.status == 422 and "kitchen" in str(refused.value)
        with pytest.raises(ClientError) as unauthorised:
            Client(server.url, "not-a-token").run(run.id)
        assert unauthorised.value.status == 401
    finally:
        server.stop()


# ----------------------------------------------------------------------------- CLI
def test_foreground_train_records_its_run_unless_told_not_to(tmp_path, capsys):
    db = tmp_path / "cli.sqlite"
    args = ["train", "--preset", "BC", "--task", "door", "--demos-file",
            str(require_shared(DOOR_DEMOS)), "--iterations", "2", "--set", "eval_episodes=1",
            "--sampler", "serial", "--db", str(db), "--tag", "cli-test", "--name", "cli bc"]
    assert dexstudio([*args, "--out", str(tmp_path / "run")]) == 0
    final = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    store = Store.open(db)
    record = store.runs.get(final["run_id"])
    assert (record.status, record.backend, record.algo, record.tags, record.name) == (
        "succeeded", "external", "bc", ["cli-test"], "cli bc")
    assert record.preset == "BC"  # the run page and reports name the preset it was made from
    written = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    assert [m["bc_loss"] for m in store.runs.metrics(record.id)] == [m["bc_loss"] for m in written]
    assert record.checkpoint_iteration == 2
    _, meta, iteration = store.runs.get_artifact(record.id, "policy_final")
    assert iteration == 2 and meta["obs_dim"] == 39
    assert dexstudio([*args, "--out", str(tmp_path / "quiet"), "--no-record"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["run_id"] is None
    assert len(store.runs.list()) == 1
    assert dexstudio([*args[:-4], "--db", str(db), "--tag", "a,b",
                      "--out", str(tmp_path / "bad")]) == 2
    assert "bad tag 'a,b'" in capsys.readouterr().err
    assert len(store.runs.list()) == 1  # the refused run left nothing behind
    store.close()


def test_resume_finds_the_runs_demos_in_the_database_it_started_in(tmp_path, capsys,
                                                                   monkeypatch):
    """A run folder remembers its database: resumed where the default database is another
    one (a new shell, another checkout), it trains on the same stored demos and continues
    its record, rather than failing on demo ids that database does not have."""
    from backend.store.transfer import import_demos

    db = tmp_path / "demos.sqlite"
    store = Store.open(db)
    import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    store.close()
    run = tmp_path / "run"
    assert dexstudio(["train", "--algo", "dapg", "--task", "door", "--db", str(db),
                      "--demos", "ids:1,2,3", "--iterations", "2", "--set", "trajectories=2",
                      "--set", "eval_episodes=1", "--set", "bc_epochs=1", "--set", "vf_epochs=1",
                      "--set", "checkpoint_every=1", "--sampler", "serial", "--out", str(run)]
                     ) == 0
    capsys.readouterr()
    assert json.loads((run / "config.json").read_text())["db"] == str(db.resolve())
    monkeypatch.setenv("DEXSTUDIO_DB", str(tmp_path / "elsewhere.sqlite"))
    assert dexstudio(["train", "--resume", str(run)]) == 0
    assert f"resuming with the run's database {db.resolve()}" in capsys.readouterr().err
    assert not (tmp_path / "elsewhere.sqlite").exists()


@pytest.mark.server
def test_cli_draws_a_progress_bar_only_on_a_terminal(tmp_path):
    """`dexstudio train` on a terminal: a tqdm bar on stderr beside the plain lines; piped:
    the plain lines only."""
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import sys
    import termios

    from tests.conftest import REPO

    args = [sys.executable, "-m", "backend.cli", "train", "--algo", "bc", "--task", "door",
            "--demos-file", str(require_shared(DOOR_DEMOS)), "--iterations", "2",
            "--set", "eval_episodes=1", "--sampler", "serial", "--no-record"]
    primary, secondary = pty.openpty()
    # A terminal has a size (a bare pty is 0 columns wide, where tqdm draws nothing).
    fcntl.ioctl(secondary, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen([*args, "--out", str(tmp_path / "tty")], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=secondary)
    os.close(secondary)
    drawn = b""
    while True:
        try:
            chunk = os.read(primary, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        drawn += chunk
    out, _ = proc.communicate(timeout=300)
    os.close(primary)
    assert proc.returncode == 0, drawn[-2000:]
    assert b"bc door: 100%" in drawn and b"2/2" in drawn, drawn[-2000:]
    assert out.decode().count("iter ") == 2  # the plain lines still go to stdout
    piped = subprocess.run([*args, "--out", str(tmp_path / "pipe")], cwd=REPO,
                           capture_output=True, timeout=300)
    assert piped.returncode == 0 and b"%|" not in piped.stderr
    assert piped.stdout.decode().count("iter ") == 2
