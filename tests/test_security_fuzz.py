"""Schemathesis against the live OpenAPI of a real server, as an admin: no 5xx on any route.

The server runs on a database with the door demos, a finished BC run and a queued
experiment; three studio sessions are kept alive (a keypoint socket each) and their ids,
like existing demo, run and experiment ids, are fed to the fuzzer through a schemathesis
config, so generated requests reach the handlers instead of stopping at 404. The admin token
gets an id the fuzzer will not guess, so `DELETE /api/tokens/{id}` cannot revoke the token
under test. The server-sent events route is left out (a stream stays open until its run
ends); the role test covers it.

Bounded: `--max-examples` per operation (8 in `make test`; `make fuzz` runs 100, and
`DEXSTUDIO_FUZZ_EXAMPLES` sets any other number) and a subprocess timeout. About 85-100 s
here beside other work, more than half of it the coverage phase (boundary values of every
parameter), which max-examples does not bound. The seed is new on every run (printed in the
failure message, and `DEXSTUDIO_FUZZ_SEED` replays it), so repeated runs explore more of the
input space than one fixed seed would.
Findings fixed at their source: ints beyond SQLite's 64 bits in ids/offsets/iterations
(OverflowError → 500, now 422 naming the parameter), and validation errors carrying
non-UTF-8 bytes or NaN (FastAPI's own handler failed to serialise them → 500, now 422).
"""

from __future__ import annotations

import json
import os
import random
import re
import subprocess
import sys
import threading

import pytest

from backend.core.config import Settings
from tests.helpers.server import Server

FUZZ_TOKEN_ID = 999_999_937
EXCLUDED = ("run_events",)


def _keep_alive(url: str, stop: threading.Event) -> None:
    import websockets.exceptions
    import websockets.sync.client

    try:
        with websockets.sync.client.connect(url, open_timeout=20) as ws:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
    except (OSError, websockets.exceptions.WebSocketException):
        return  # the fuzzer closed the session: nothing to keep alive


@pytest.mark.slow
def test_schemathesis_finds_no_server_errors(tmp_path):
    from tests.helpers.data import door_database
    from tests.helpers.runs import finished_bc_run

    db = tmp_path / "fuzz.sqlite"
    store = door_database(db)
    demo_ids = [r.id for r in store.demos.list()]
    token, record = store.tokens.create("fuzzer", "admin")
    with store.database.write() as handle:
        handle.conn.execute("UPDATE tokens SET id = ? WHERE id = ?", [FUZZ_TOKEN_ID, record.id])
    run_id = finished_bc_run(store, Settings(db=db, workers=0), demos="ids:1,2", owner="fuzzer")
    store.close()

    server = Server(db).wait_ready()
    stop = threading.Event()
    keepers = []
    try:
        sessions = []
        with server.client(token) as client:
            for _ in range(3):
                created = client.post("/api/studio/sessions", json={"input_source": "stream"})
                assert created.status_code == 201
                sessions.append(created.json()["id"])
            # An experiment (its two runs stay queued: the server has no workers), so the
            # report and experiment routes are reached rather than answered with 404.
            experiment = client.post("/api/experiments", json={
                "name": "fuzzed", "tasks": ["door"], "seeds": [0, 1], "demos": "ids:1,2",
                "iterations": 1, "variants": [{"name": "bc", "preset": "BC"}]})
            assert experiment.status_code == 201, experiment.text
        for sid in sessions:
            url = f"ws://127.0.0.1:{server.port}/ws/studio/{sid}?token={token}"
            keeper = threading.Thread(target=_keep_alive, args=(url, stop), daemon=True)
            keeper.start()
            keepers.append(keeper)
        seed = os.environ.get("DEXSTUDIO_FUZZ_SEED") or str(random.randrange(2**31))
        examples = os.environ.get("DEXSTUDIO_FUZZ_EXAMPLES") or "8"
        config = tmp_path / "schemathesis.toml"
        config.write_text(
            f"[dictionaries.sessions]\nvalues = {json.dumps(sessions)}\n"
            f"[dictionaries.demos]\nvalues = {json.dumps(demo_ids[3:])}\n"
            f"[dictionaries.runs]\nvalues = [{run_id}]\n"
            f"[dictionaries.experiments]\nvalues = [{experiment.json()['id']}]\n"
            "[parameters]\n"
            '"path.session_id" = { dictionary = "sessions", probability = 0.9 }\n'
            '"path.demo_id" = { dictionary = "demos", probability = 0.6 }\n'
            '"path.run_id" = { dictionary = "runs", probability = 0.6 }\n'
            '"path.experiment_id" = { dictionary = "experiments", probability = 0.6 }\n')
        # One worker: with two, hypothesis parses lambda sources in both threads at once and
        # CPython 3.11's ast.parse is not thread-safe ("AST constructor recursion depth
        # mismatch"), an occasional crash of the fuzzer itself, not of our server.
        command = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "run",
                   f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {token}",
                   "--checks", "not_a_server_error", "--max-examples", examples, "--seed", seed,
                   "--phases", "examples,coverage,fuzzing,stateful", "--workers", "1",
                   "--request-timeout", "30", "--no-shrink"]
        for operation in EXCLUDED:
            command += ["--exclude-operation-id", operation]
        proc = subprocess.run(command, capture_output=True, text=True,
                              timeout=420 + 30 * int(examples),
                              cwd=tmp_path)
    finally:
        stop.set()
        for keeper in keepers:
            keeper.join(timeout=10)
        server.stop()
    output = proc.stdout + proc.stderr
    log = server.log_path.read_text()
    unhandled = re.findall(r"unhandled error on (\S+ \S+)", log)
    replay = f"(seed {seed}: DEXSTUDIO_FUZZ_SEED={seed} replays it)"
    assert not unhandled, f"the server logged unhandled errors {replay}: {sorted(set(unhandled))}"
    assert " 500 Internal Server Error" not in log, replay
    tested = re.search(r"Tested: (\d+)", output)
    assert tested and int(tested.group(1)) >= 40, output[-3000:]
    assert proc.returncode == 0, f"{replay}\n{output[-6000:]}"
    assert re.search(r"(\d+) generated, \1 passed", output), output[-3000:]
