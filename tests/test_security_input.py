"""Hostile input: malicious pickles (demo upload, policy CLI), path traversal on every file
route, oversize bodies (Content-Length, chunked, just over), out-of-range config values,
hostile keypoint messages, the session and queued-run caps, and the shape of every error.

Pickle payloads would create a marker file if anything in them ran: each test checks the
marker never appears. Traversal and body-limit tests use a real `dexstudio serve` process and
raw HTTP request targets (no client-side normalisation of `..` or `%2f`).
"""

from __future__ import annotations

import builtins
import http.client
import io
import json
import os
import pickle
import secrets
import socket
import subprocess
import uuid
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings, frontend_dir
from backend.store import Store
from tests.helpers.data import door_database, role_tokens
from tests.helpers.runs import finished_bc_run
from tests.helpers.server import Server, dexstudio


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def app_env(tmp_path_factory):
    """(client, store, tokens) of an in-process app on a database with three door demos."""
    db = tmp_path_factory.mktemp("input") / "input.sqlite"
    store = door_database(db, keep=3)
    tokens = role_tokens(store)
    settings = Settings(db=db, auth=True, workers=0, max_queued_runs_per_token=3)
    with TestClient(create_app(settings)) as client:
        yield client, store, tokens
    store.close()


# ====================================================================== pickles
def _payloads(marker: Path) -> dict[str, bytes]:
    """Pickles that would create `marker` (or reach a dangerous callable) if loaded naively."""
    command = f"touch {marker}"

    class System:
        def __reduce__(self):
            return (os.system, (command,))

    class Open:
        def __reduce__(self):
            return (builtins.open, (str(marker), "w"))

    class Exec:
        def __reduce__(self):
            return (builtins.exec, (f"open({str(marker)!r}, 'w').close()",))

    class Popen:
        def __reduce__(self):
            return (subprocess.Popen, (["touch", str(marker)],))

    class Eval:
        def __reduce__(self):
            return (builtins.eval, (f"__import__('os').system({command!r})",))

    arrays = {"observations": np.zeros((3, 39)), "actions": np.zeros((3, 28)),
              "rewards": np.zeros(3)}
    payloads = {f"os.system/protocol{p}": pickle.dumps([System()], protocol=p) for p in (0, 2, 5)}
    payloads.update({
        "builtins.open": pickle.dumps([Open()]),
        "builtins.exec": pickle.dumps([Exec()]),
        "builtins.eval": pickle.dumps([Eval()]),
        "subprocess.Popen": pickle.dumps([Popen()]),
        # An exploit hidden in an otherwise valid DAPG demo (inside allowed containers).
        "nested-in-demo": pickle.dumps([{**arrays, "init_state_dict": OrderedDict(qpos=System())}]),
        "object-array": pickle.dumps([{**arrays, "rewards": np.array([System()], dtype=object)}]),
        # GLOBAL opcode written by hand: `posix system` + REDUCE.
        "hand-written-global": (b"cposix\nsystem\n(V" + command.encode() + b"\ntR."),
    })

    class WithPersistentId(pickle.Pickler):
        def persistent_id(self, obj):
            return "external" if isinstance(obj, np.ndarray) else None

    buffer = io.BytesIO()
    WithPersistentId(buffer).dump([arrays])
    payloads["persistent-id"] = buffer.getvalue()
    payloads["truncated"] = pickle.dumps([arrays])[:200]
    return payloads


def test_malicious_demo_pickles_are_refused_and_run_nothing(app_env, tmp_path):
    client, store, tokens = app_env
    marker = tmp_path / "pwned"
    before = store.demos.count()
    for name, data in _payloads(marker).items():
        response = client.post("/api/demos/import", headers=bearer(tokens["demonstrator"]),
                               files={"file": (f"{name}.pickle", data, "application/octet-stream")},
                               data={"task": "door", "format": "dapg"})
        assert response.status_code == 422, (name, response.status_code, response.text)
        error = response.json()["detail"][0]
        assert error["loc"] == ["body", "file"], (name, error)
        assert "Traceback" not in response.text
        assert not marker.exists(), f"{name}: the pickle ran code"
    refused = client.post("/api/demos/import", headers=bearer(tokens["demonstrator"]),
                          files={"file": ("x.pickle", _payloads(marker)["os.system/protocol2"])},
                          data={"task": "door"}).json()["detail"][0]["msg"]
    assert "refused" in refused and "system" in refused
    assert store.demos.count() == before
    assert not marker.exists()


@pytest.mark.server
def test_malicious_policy_and_demo_files_are_refused_by_the_cli(tmp_path):
    import torch

    marker = tmp_path / "pwned"
    evil_pickle = tmp_path / "relocate-v0.pickle"
    evil_pickle.write_bytes(_payloads(marker)["os.system/protocol2"])

    class System:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil_pt = tmp_path / "policy.pt"
    torch.save({"state_dict": System(), "architecture": {}}, evil_pt)
    db = tmp_path / "cli.sqlite"
    commands = {
        "policies import-dapg": ["policies", "import-dapg", str(evil_pickle), "--task", "relocate",
                                 "-o", str(tmp_path / "out.pt")],
        "eval (mjrl pickle)": ["eval", str(evil_pickle), "--task", "relocate", "--episodes", "1"],
        "eval (.pt)": ["eval", str(evil_pt), "--task", "relocate", "--episodes", "1"],
        "demos import": ["demos", "import", str(evil_pickle), "--task", "door"],
    }
    for name, args in commands.items():
        proc = dexstudio(*args, db=db, check=False, timeout=120)
        assert proc.returncode == 2, (name, proc.returncode, proc.stdout, proc.stderr)
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("error: ") and "refus" in last, (name, proc.stderr)
        assert "Traceback" not in proc.stderr, (name, proc.stderr)
        assert not marker.exists(), f"{name}: the file ran code"
    assert Store.open(db).demos.count() == 0
    assert not (tmp_path / "out.pt").exists()


# ====================================================================== live server
@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A real server (upload limit 1 MB) with one door demo and a finished BC run's policy."""
    folder = tmp_path_factory.mktemp("live")
    db = folder / "live.sqlite"
    store = door_database(db)
    token = store.tokens.create("admin", "admin")[0]
    finished_bc_run(store, Settings(db=db, workers=0), demos="ids:1", owner="admin")
    server = Server(db, extra_env={"DEXSTUDIO_MAX_UPLOAD_MB": "1"}).wait_ready()
    try:
        yield server, token, store, folder
    finally:
        server.stop()
        store.close()


def raw_request(server: Server, method: str, target: str, headers: dict[str, str] | None = None,
                body: bytes | None = None) -> tuple[int, bytes]:
    """One request with the request target sent exactly as given."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        connection.putrequest(method, target, skip_accept_encoding=True)
        for name, value in (headers or {}).items():
            connection.putheader(name, value)
        if body is not None:
            connection.putheader("Content-Length", str(len(body)))
        connection.endheaders(body)
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


@pytest.mark.server
def test_path_traversal_is_refused_on_every_file_route(live):
    server, token, _, folder = live
    secret = folder / f"secret-{uuid.uuid4().hex}.txt"
    marker = secrets.token_hex(16)
    secret.write_text(marker)
    static = frontend_dir() / "static"
    up = os.path.relpath(secret, static)  # ../../../…/secret-….txt
    pyproject = "..%2f..%2fpyproject.toml"
    bases = ["/static/", "/static/swagger/", "/static/mediapipe/", "/static/vendor/", "/studio/",
             "/viser/", "/favicon.ico/", "/guide/", "/guide/guide/"]
    tails = [pyproject, "%2e%2e%2f%2e%2e%2fpyproject.toml", "..%5c..%5cpyproject.toml",
             "....%2f%2f....%2f%2fpyproject.toml", "..%252f..%252fpyproject.toml",
             "%2fetc%2fpasswd", "../../../../../../etc/passwd", "app.css%00.html",
             up.replace("/", "%2f"), "..", "%2e%2e", "package.json", "index.html",
             secret.as_posix().replace("/", "%2f")]
    targets = [base + tail for base in bases for tail in tails
               if not (base == "/guide/" and tail == "index.html")]  # the guide's real page
    targets += [  # downloads: format/which/task are allow-lists, ids are integers
        f"/api/demos/1/download?format={pyproject}",
        f"/api/demos/export?task={pyproject}&format=json",
        "/api/demos/export?task=door&format=..%2f..%2fjson",
        "/api/demos/export?task=door&ids=..%2f1",
        f"/api/demos/{pyproject}/download",
        f"/api/runs/1/policy?format={pyproject}",
        f"/api/runs/1/policy?which={pyproject}",
        f"/api/policies/1/download?which={pyproject}",
        f"/api/policies/{pyproject}/download",
        "/api/runs/1/reward-map?iteration=..%2f..",
    ]
    leaks, bad_status = [], []
    for target in targets:
        status, body = raw_request(server, "GET", target, bearer(token))
        if not 400 <= status < 500:
            bad_status.append(f"{target}: {status}")
        text = body.decode("latin-1")
        if marker in text or "root:x:0:0" in text or "[project]" in text or "[build-system]" in text:
            leaks.append(target)
    assert not leaks, f"file content leaked: {leaks}"
    assert not bad_status, "\n".join(bad_status)
    # The same routes serve their real files (so the 4xx above are refusals, not outages).
    for target in ("/static/app.css", "/static/swagger/swagger-ui.css", "/static/mediapipe/hands.js",
                   "/static/vendor/plotly.min.js", "/studio/studio.js", "/favicon.ico"):
        assert raw_request(server, "GET", target)[0] == 200, target
    assert raw_request(server, "GET", "/viser/", bearer(token))[0] == 200
    assert raw_request(server, "GET", "/api/demos/1/download?format=npz", bearer(token))[0] == 200
    assert raw_request(server, "GET", "/api/runs/1/policy", bearer(token))[0] == 200


def _read_http_response(sock: socket.socket, timeout: float) -> tuple[int, dict[str, str], bytes]:
    sock.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    length = int(headers.get("content-length", "0"))
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return int(lines[0].split()[1]), headers, body


def _declare_upload(server: Server, length: int, headers: dict[str, str]) -> tuple[int, dict]:
    """Send only the headers of an upload declaring `length` bytes and read the answer. The
    body never comes: an answer at all shows the server did not wait for it (a server that
    did would leave the read to time out), on a loaded machine as on a quiet one."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        head = ["POST /api/demos/import HTTP/1.1", f"Host: 127.0.0.1:{server.port}",
                "Content-Type: multipart/form-data; boundary=xyz", f"Content-Length: {length}",
                *(f"{k}: {v}" for k, v in headers.items())]
        sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())
        status, _, body = _read_http_response(sock, timeout=60)
        return status, json.loads(body)


def _multipart(file_bytes: bytes, task: str = "door") -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"task\"\r\n\r\n{task}\r\n"
             f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"d.json\"\r\n"
             "Content-Type: application/json\r\n\r\n").encode() + file_bytes + \
        f"\r\n--{boundary}--\r\n".encode()
    return parts, f"multipart/form-data; boundary={boundary}"


@pytest.mark.server
def test_oversize_uploads_get_413_before_the_body_and_store_nothing(live):
    import httpx

    server, token, store, _ = live
    before = store.demos.count()
    # 10 GB declared, nothing sent: answered from the header alone.
    status, body = _declare_upload(server, 10 * 2**30, bearer(token))
    assert status == 413 and "exceeds the limit" in body["detail"]
    # Without a token, even an upload within the limit is refused before its body arrives.
    status, body = _declare_upload(server, 100_000, {})
    assert status == 401 and body == {"detail": "a valid API token is required"}
    # Chunked (no Content-Length): counted while it streams, stopped past the limit.
    data, content_type = _multipart(b"0" * 3_000_000)

    def chunks():
        for i in range(0, len(data), 65536):
            yield data[i:i + 65536]

    with httpx.Client(base_url=server.url, timeout=30) as client:
        response = client.post("/api/demos/import", content=chunks(),
                               headers={**bearer(token), "Content-Type": content_type})
        assert "content-length" not in response.request.headers  # really sent chunked
        assert response.status_code == 413, response.text
        assert "exceeds the limit" in response.json()["detail"]
        # A file just over the limit (within the multipart allowance): the route's own 413.
        limit = 2**20
        data, content_type = _multipart(b"0" * (limit + 10))
        response = client.post("/api/demos/import", content=data,
                               headers={**bearer(token), "Content-Type": content_type})
        assert response.status_code == 413 and response.headers["content-type"] == "application/json"
        # A JSON body over the limit on any other route.
        big = client.post("/api/runs", json={"task": "door", "name": "x" * 1_200_000},
                          headers=bearer(token))
        assert big.status_code == 413 and big.json()["detail"].startswith("request body of")
        # Under the limit, the same route works (the refusals above are about size only).
        ok = client.get("/api/demos/export", params={"task": "door", "ids": "1", "format": "json"},
                        headers=bearer(token))
        data, content_type = _multipart(ok.content)
        assert len(data) < limit
        created = client.post("/api/demos/import", content=data,
                              headers={**bearer(token), "Content-Type": content_type})
        assert created.status_code == 201, created.text
        client.delete(f"/api/demos/{created.json()['ids'][0]}", headers=bearer(token))
    assert store.demos.count() == before


# ====================================================================== config values
def _post_raw(client: TestClient, url: str, text: str, token: str, method: str = "POST"):
    return client.request(method, url, content=text, headers={
        **bearer(token), "Content-Type": "application/json"})


def _loc(response) -> list:
    detail = response.json()["detail"]
    assert isinstance(detail, list), detail
    return detail[0]["loc"]


def test_config_values_are_range_checked_and_the_field_is_named(app_env):
    client, store, tokens = app_env
    researcher = tokens["researcher"]
    runs_before = len(store.runs.list())
    launch = '{{"preset": "BC", "task": "door", "demos": "ids:1", {}}}'
    cases = {
        '"config": {"lr": NaN}': ["body", "config", "lr"],
        '"config": {"lr": Infinity}': ["body", "config", "lr"],
        '"config": {"lr": -Infinity}': ["body", "config", "lr"],
        '"config": {"lr": 1e999}': ["body", "config", "lr"],
        '"config": {"lr": -0.5}': ["body", "config", "lr"],
        '"config": {"epochs": 100000000000000000000000000000}': ["body", "config", "epochs"],
        '"config": {"epochs": -3}': ["body", "config", "epochs"],
        '"config": {"epochs": "many"}': ["body", "config", "epochs"],
        '"config": {"no_such_field": 1}': ["body", "config", "no_such_field"],
        '"seeds": [-1]': ["body", "seeds"],
        '"seeds": [1180591620717411303424]': ["body", "seeds"],
        '"seeds": []': ["body", "seeds"],
        '"task_overrides": {"horizon": NaN}': ["body", "task_overrides"],
        '"task_overrides": {"horizon": -1}': ["body", "task_overrides"],
        '"task_overrides": {"horizon": 100000000000000000000}': ["body", "task_overrides"],
        '"demos": "ids:99999999999999999999999"': ["body", "demos"],
    }
    for fragment, loc in cases.items():
        response = _post_raw(client, "/api/runs", launch.format(fragment), researcher)
        assert response.status_code == 422, (fragment, response.text)
        assert _loc(response)[:len(loc)] == loc, (fragment, response.json())
    assert len(store.runs.list()) == runs_before, "an invalid launch queued something"

    demonstrator = tokens["demonstrator"]
    studio = {
        '{"seed": NaN}': ["body", "seed"],
        '{"seed": -1}': ["body", "seed"],
        '{"max_record_steps": 1000000000}': ["body", "max_record_steps"],
        '{"task": "juggle"}': ["body", "task"],
        '{"demonstrator": ""}': ["body", "demonstrator"],
    }
    for text, loc in studio.items():
        response = _post_raw(client, "/api/studio/sessions", text, demonstrator)
        assert response.status_code == 422 and _loc(response) == loc, (text, response.text)
    for text, field in {'{"pso": {"n_particles": NaN}}': "n_particles",
                        '{"pso": {"c1": 1e999}}': "c1",
                        '{"pso": {"iterations": 1000000000}}': "iterations",
                        '{"pso": {"warp": 1}}': "warp"}.items():
        response = _post_raw(client, "/api/studio/sessions", text, demonstrator)
        assert response.status_code == 422 and field in response.text, (text, response.text)
    session = client.post("/api/studio/sessions", json={"input_source": "teleop"},
                          headers=bearer(demonstrator)).json()["id"]
    try:
        base = f"/api/studio/sessions/{session}"
        for url, text, expect in [
                (f"{base}/teleop", '{"position": [NaN, 0, 0]}', "position"),
                (f"{base}/teleop", '{"grasp": 2}', "grasp"),
                (f"{base}/teleop", '{"wxyz": [1, 0, 0]}', "wxyz"),
                (f"{base}/reset", '{"seed": -5}', "seed"),
                (f"{base}/playback", '{"demo_id": 1180591620717411303424}', "demo_id"),
                (f"{base}/playback/seek", '{"step": -1}', "step")]:
            response = _post_raw(client, url, text, demonstrator)
            assert response.status_code == 422 and expect in response.text, (url, text, response.text)
        patched = _post_raw(client, base, '{"pso": {"c2": Infinity}}', demonstrator, "PATCH")
        assert patched.status_code == 422 and "c2" in patched.text
        # The session took none of it and carries on.
        status = client.get(base, headers=bearer(demonstrator)).json()
        assert status["last_error"] is None and status["settings"]["pso"] == {}
    finally:
        client.delete(f"/api/studio/sessions/{session}", headers=bearer(demonstrator))

    huge = 2**70
    for url, loc in [(f"/api/runs/{huge}", ["path", "run_id"]),
                     (f"/api/demos/{huge}", ["path", "demo_id"]),
                     (f"/api/policies/{huge}/download", ["path", "run_id"]),
                     (f"/api/runs/1/reward-map?iteration={huge}", ["query", "iteration"]),
                     (f"/api/demos?offset={huge}", ["query", "offset"]),
                     ("/api/demos?limit=0", ["query", "limit"]),
                     ("/api/demos?limit=1000000", ["query", "limit"]),
                     (f"/api/demos/export?task=door&ids={huge}", ["query", "ids"])]:
        response = client.get(url, headers=bearer(tokens["admin"]))
        assert response.status_code == 422 and _loc(response) == loc, (url, response.text)
    listing = client.get(f"/api/runs?ids={huge}", headers=bearer(researcher))
    assert listing.status_code == 200 and listing.json()["count"] == 0


def test_hostile_bodies_get_json_errors_never_500(app_env):
    client, _, tokens = app_env
    admin = bearer(tokens["admin"])
    png = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256))
    cases = [
        # A binary multipart body on a JSON route (FastAPI's own handler answered 500 here).
        ("PATCH", "/api/demos/import", {"files": {"file": ("x.png", png)}, "data": {"task": ""}}),
        ("PATCH", "/api/demos/1", {"content": png, "headers": {"Content-Type": "application/json"}}),
        ("POST", "/api/runs", {"content": b"{\"task\": ", "headers": {"Content-Type": "application/json"}}),
        ("POST", "/api/runs", {"content": b"[1, 2]", "headers": {"Content-Type": "application/json"}}),
        ("POST", "/api/runs", {"content": b"{\"task\": \"door\", \"seeds\": [NaN]}",
                               "headers": {"Content-Type": "application/json"}}),
        ("POST", "/api/tokens", {"json": {"name": "x" * 5000, "role": "root"}}),
        ("POST", "/api/demos/import", {"data": {"task": "door"}}),  # no file
        ("POST", "/api/demos/import", {"files": {"file": ("x.npz", b"PK\x03\x04broken")},
                                       "data": {"task": "door"}}),
        ("POST", "/api/demos/import", {"files": {"file": ("x.json", b"{\"format\": 7}")},
                                       "data": {"task": "door"}}),
        ("GET", "/api/demos?limit=lots", {}),
        ("GET", "/api/demos?order_by=id;DROP TABLE demos", {}),
        ("GET", "/api/runs?status=exploded", {}),
    ]
    for method, url, kwargs in cases:
        headers = {**admin, **kwargs.pop("headers", {})}
        response = client.request(method, url, headers=headers, **kwargs)
        assert 400 <= response.status_code < 500, (method, url, response.status_code, response.text)
        assert response.headers["content-type"] == "application/json", (method, url)
        body = response.json()
        assert "detail" in body and "Traceback" not in response.text and 'File "' not in response.text
        if isinstance(body["detail"], list):
            assert all("loc" in e and "msg" in e for e in body["detail"]), body
    # The demos table is still there after the SQL-looking order_by.
    assert client.get("/api/demos", headers=admin).json()["total"] == 3


def test_an_internal_error_is_json_without_a_trace(tmp_path):
    app = create_app(Settings(db=tmp_path / "boom.sqlite", auth=False, workers=0))

    @app.get("/api/boom")
    def boom() -> dict:
        raise RuntimeError("secret internals /etc/shadow")

    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/api/boom")
    assert response.status_code == 500
    assert response.json() == {"detail": "internal server error"}


# ====================================================================== caps
def test_an_experiment_over_the_cap_is_refused_by_its_dry_run_too(app_env):
    client, store, tokens = app_env
    experiment = {"name": "over the cap", "tasks": ["door"], "seeds": [1, 2], "demos": "ids:1",
                  "iterations": 1, "variants": [{"name": "a", "preset": "BC"},
                                                {"name": "b", "preset": "BC"}]}
    before = store.runs.count_active("t-researcher")
    for query in ("?dry_run=true", ""):
        response = client.post(f"/api/experiments{query}", json=experiment,
                               headers=bearer(tokens["researcher"]))
        assert response.status_code == 422, response.text
        error = response.json()["detail"][0]
        assert error["loc"] == ["body"] and error["type"] == "limit_exceeded"
        assert "at most 3" in error["msg"] and "4 more asked" in error["msg"], error
        assert "DEXSTUDIO_MAX_QUEUED_RUNS_PER_TOKEN" in error["msg"]
    assert store.runs.count_active("t-researcher") == before
    assert client.get("/api/experiments", headers=bearer(tokens["researcher"])).json() == []


def test_queued_runs_are_capped_per_token(app_env):
    client, store, tokens = app_env
    launch = {"preset": "BC", "task": "door", "demos": "ids:1", "config": {"epochs": 1}}
    first = client.post("/api/runs", json={**launch, "seeds": [1, 2]}, headers=bearer(tokens["researcher"]))
    assert first.status_code == 201
    over = client.post("/api/runs", json={**launch, "seeds": [3, 4]}, headers=bearer(tokens["researcher"]))
    assert over.status_code == 422
    error = over.json()["detail"][0]
    assert error["loc"] == ["body", "seeds"] and error["type"] == "limit_exceeded"
    assert "at most 3" in error["msg"]
    assert store.runs.count_active("t-researcher") == 2  # nothing of the refused launch
    # The cap is per token: another token may still launch; a cancelled run frees a slot.
    assert client.post("/api/runs", json={**launch, "seeds": [5]},
                       headers=bearer(tokens["admin"])).status_code == 201
    run_id = first.json()["runs"][0]["id"]
    assert client.post(f"/api/runs/{run_id}/cancel", headers=bearer(tokens["researcher"])).status_code == 200
    again = client.post("/api/runs", json={**launch, "seeds": [6, 7]}, headers=bearer(tokens["researcher"]))
    assert again.status_code == 201
    for run in store.runs.list(status="queued"):
        store.runs.request_cancel(run.id)


def test_the_studio_session_cap_holds_under_concurrent_creates(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    db = tmp_path / "cap.sqlite"
    token = Store.open(db).tokens.create("d", "demonstrator")[0]
    settings = Settings(db=db, auth=True, workers=0, max_studio_sessions=2)
    with TestClient(create_app(settings)) as client:
        with ThreadPoolExecutor(6) as pool:
            results = list(pool.map(lambda _: client.post(
                "/api/studio/sessions", json={"input_source": "teleop"}, headers=bearer(token)),
                range(6)))
        statuses = sorted(r.status_code for r in results)
        assert statuses == [201, 201, 429, 429, 429, 429], statuses
        refused = next(r for r in results if r.status_code == 429).json()["detail"]
        assert "all 2 studio sessions are in use" in refused
        assert len(client.get("/api/studio/sessions", headers=bearer(token)).json()) == 2


# ====================================================================== keypoints
def test_hostile_keypoint_messages_are_rejected_while_the_session_goes_on(app_env):
    from backend.retarget.synthetic import SyntheticDemonstrator
    from backend.sim import tasks

    client, store, tokens = app_env
    headers = bearer(tokens["demonstrator"])
    sid = client.post("/api/studio/sessions", json={"input_source": "stream"}, headers=headers).json()["id"]
    init = client.post(f"/api/studio/sessions/{sid}/reset", json={"seed": 3}, headers=headers).json()
    demo = SyntheticDemonstrator(tasks.load("relocate"), seed=3)
    state = {k: np.asarray(v) for k, v in init["init_state"].items()}
    frames = [f.to_json() for f in demo.episode(state, steps=40, seed=3)]
    good = np.asarray(frames[0]["keypoints"])

    def receive_until(ws, kind: str) -> dict:
        for _ in range(500):
            message = ws.receive_json()
            if message["type"] == kind:
                return message
        raise AssertionError(f"no {kind!r} reply")

    hostile = {
        "21×4": [[*p, 0.0] for p in good.tolist()],
        "21×2": [p[:2] for p in good.tolist()],
        "ragged": [*good.tolist()[:20], [0.0, 0.0]],
        "1e300 m": (good * 1e300).tolist(),
        "deep": [[[[[0.0]]]]] * 21,
        "strings": [["a", "b", "c"]] * 21,
        "empty": [],
        "not a list": 7,
    }
    with client.websocket_connect(f"/ws/studio/{sid}", headers=headers) as ws:
        assert ws.receive_json()["type"] == "welcome"
        assert client.post(f"/api/studio/sessions/{sid}/recording/start", headers=headers).status_code == 200
        t = 100.0
        for i, frame in enumerate(frames[:15]):
            t += 0.01
            ws.send_text(json.dumps({"type": "keypoints", "seq": i, **frame, "t": t}))
        first = receive_until(ws, "state")
        for name, keypoints in hostile.items():
            ws.send_text(json.dumps({"type": "keypoints", "seq": 900, "t": t + 0.001,
                                     "keypoints": keypoints}))
            reply = receive_until(ws, "error")
            assert reply["code"] == "bad_keypoints" and reply["seq"] == 900, (name, reply)
        for name, extra in {"confidence 5": {"confidence": [5.0] * 21},
                            "confidence NaN string": {"confidence": ["NaN"] * 21},
                            "confidence short": {"confidence": [1.0] * 3},
                            "handedness": {"handedness": "tentacle"},
                            "unknown field": {"colour": "red"},
                            "t NaN string": {"t": "NaN"},
                            "t string": {"t": "soon"},
                            "t backwards": {"t": 1.0}}.items():
            message = {"type": "keypoints", "seq": 901, "t": t + 0.001, "keypoints": frames[15]["keypoints"],
                       **extra}
            ws.send_text(json.dumps(message))
            assert receive_until(ws, "error")["code"] == "bad_keypoints", name
        ws.send_text('{"type": "keypoints", "seq": 902, "t": Infinity, "keypoints": []}')
        assert receive_until(ws, "error")["code"] == "bad_json"
        for i, frame in enumerate(frames[15:], start=15):
            t += 0.01
            ws.send_text(json.dumps({"type": "keypoints", "seq": i, **frame, "t": t}))
        last = first
        while last["seq"] < len(frames) - 1:
            last = receive_until(ws, "state")
        assert last["step"] > first["step"] and last["recording"]
    status = client.get(f"/api/studio/sessions/{sid}", headers=headers).json()
    assert status["last_error"] is None and status["recording"]["state"] == "recording"
    assert status["frames_rejected"] >= len(hostile) + 7
    saved = client.post(f"/api/studio/sessions/{sid}/recording/save", json={}, headers=headers)
    assert saved.status_code == 200
    demo_id = saved.json()["demo_id"]
    assert store.demos.get(demo_id).length == saved.json()["steps"] > 0
    trajectory = store.demos.load(demo_id)
    # Steps before the first frame hold NaN keypoints by design; no hostile value got in.
    assert np.all(np.isfinite(trajectory.observations))
    assert np.nanmax(np.abs(trajectory.keypoints)) < 10.0
    store.demos.delete(demo_id)
    client.delete(f"/api/studio/sessions/{sid}", headers=headers)


# ====================================================================== deployment
@pytest.mark.server
def test_behind_a_tls_proxy_the_session_cookies_are_secure(live):
    server, token, _, _ = live
    for proto, secure in (("https", True), (None, False)):
        headers = {"X-Forwarded-Proto": proto} if proto else {}
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
        try:
            connection.request("GET", f"/login?token={token}", headers=headers)
            response = connection.getresponse()
            cookies = response.headers.get_all("set-cookie")
            response.read()
        finally:
            connection.close()
        assert response.status == 303 and len(cookies) == 2
        session = next(c for c in cookies if c.startswith("dex_session="))
        assert "HttpOnly" in session and "SameSite=strict" in session
        assert all(("Secure" in c) == secure for c in cookies), (proto, cookies)
