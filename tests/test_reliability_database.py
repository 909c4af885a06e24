"""A locked or read-only database, and server restarts, with real processes.

* Locked: another process holds a write transaction longer than the server's busy timeout
  (`DEXSTUDIO_BUSY_TIMEOUT_S`, short here). Reads go on; writes answer 503 JSON naming the
  locked database; a studio recording survives the refused save and saves once the lock is
  gone; a lock shorter than the timeout is waited out (the write succeeds).
* Read-only: the server starts on a read-only database file, serves reads, and answers every
  write with 503 naming the read-only file.
* Restarts: a keypoint socket gets a close frame when the server stops, its session is gone
  after the restart (close 4404, which makes the studio page start a new session), and a new
  session works. `dexstudio db backup` / `db check` work on a live database.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from backend.store import Store
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.server import REPO, Server, dexstudio, last_json

pytestmark = pytest.mark.server  # CLI, server and worker subprocesses

HOLD_LOCK = """
import select, sqlite3, sys
conn = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=30)
conn.execute("BEGIN IMMEDIATE")
conn.execute("UPDATE demos SET notes = 'held' WHERE id = 1")
print("locked", flush=True)
select.select([sys.stdin], [], [], float(sys.argv[2]))  # until told to release, at most argv[2] s
conn.execute("ROLLBACK")
print("released", flush=True)
"""


def _database(tmp_path: Path, demos: int = 3) -> tuple[Path, str]:
    db = tmp_path / "reliability.sqlite"
    store = Store.open(db)
    import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    for demo_id in range(demos + 1, store.demos.count() + 1):
        store.demos.delete(demo_id)
    token = store.tokens.create("admin", "admin")[0]
    store.close()
    return db, token


@contextlib.contextmanager
def lock_held(db: Path, seconds: float, *, release_on_exit: bool = True):
    """Another process holding the write lock (yields once it has it) until the block ends
    (`release_on_exit`) or at most `seconds`."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(db), str(seconds)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        yield proc
    finally:
        if release_on_exit and proc.poll() is None:
            proc.stdin.write("release\n")
            proc.stdin.flush()
        proc.wait(timeout=seconds + 30)
        proc.stdin.close()
        proc.stdout.close()


def test_a_locked_database_gives_503_reads_go_on_and_writes_resume(tmp_path):
    db, token = _database(tmp_path)
    server = Server(db, extra_env={"DEXSTUDIO_BUSY_TIMEOUT_S": "0.5"}).wait_ready()
    try:
        with server.client(token) as client:
            session = client.post("/api/studio/sessions", json={"input_source": "teleop"}).json()["id"]
            recording = f"/api/studio/sessions/{session}/recording"
            assert client.post(f"{recording}/start").status_code == 200
            time.sleep(0.5)
            assert client.post(f"{recording}/stop").json()["steps"] > 0
            upload = client.get("/api/demos/export", params={"task": "door", "ids": "1",
                                                             "format": "npz"}).content
            with lock_held(db, 60.0) as holder:
                # Answered while the other process still holds the write lock (checked below):
                # reads do not take it (WAL). A read that needed it would have got the 503.
                listing = client.get("/api/demos")
                assert listing.status_code == 200 and listing.json()["total"] == 3
                start = time.perf_counter()
                patched = client.patch("/api/demos/2", json={"notes": "during the lock"})
                waited = time.perf_counter() - start
                assert patched.status_code == 503, patched.text
                assert "locked" in patched.json()["detail"] and str(db) in patched.json()["detail"]
                assert patched.headers["retry-after"] == "2"
                # It retried (4 tries of the 0.5 s busy timeout) before answering; no upper
                # bound: a loaded machine only makes the wait longer, and the 503 itself shows
                # it did not wait for the lock to go.
                assert waited > 1.5
                imported = client.post("/api/demos/import", files={"file": ("d.npz", upload)},
                                       data={"task": "door"})
                assert imported.status_code == 503 and "locked" in imported.json()["detail"]
                saved = client.post(f"{recording}/save", json={})
                assert saved.status_code == 503 and "locked" in saved.json()["detail"]
                assert holder.poll() is None  # the lock really was held all along
            # Lock gone: the same requests succeed; the refused episode was kept for the retry.
            assert client.patch("/api/demos/2", json={"notes": "after"}).status_code == 200
            retried = client.post(f"{recording}/save", json={})
            assert retried.status_code == 200, retried.text
            assert client.get(f"/api/demos/{retried.json()['demo_id']}").json()["source"] == "teleop"
            # A lock shorter than the busy timeout × retries is simply waited out.
            with lock_held(db, 1.0, release_on_exit=False):
                start = time.perf_counter()
                assert client.patch("/api/demos/2", json={"notes": "waited"}).status_code == 200
                assert time.perf_counter() - start > 0.5
        counts = Store.open(db)
        assert counts.demos.count() == 4  # 3 + the saved episode; the refused import: nothing
        assert counts.demos.get(2).notes == "waited" and counts.demos.get(1).notes == ""
        counts.close()
    finally:
        server.stop()


@contextlib.contextmanager
def read_only(path: Path):
    """Make `path` read-only even for root (chattr +i), undone afterwards."""
    if os.geteuid() != 0:
        path.chmod(0o444)
        try:
            yield
        finally:
            path.chmod(0o644)
        return
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(path)]).returncode != 0:
        pytest.skip("cannot make a file read-only for root on this filesystem")
    try:
        yield
    finally:
        subprocess.run([chattr, "-i", str(path)], check=True)


def test_a_read_only_database_serves_reads_and_refuses_writes_clearly(tmp_path):
    db, token = _database(tmp_path)
    with read_only(db):
        conn = sqlite3.connect(db, isolation_level=None)
        with pytest.raises(sqlite3.OperationalError, match="readonly"):  # really read-only
            conn.execute("UPDATE demos SET notes = 'x'")
        conn.close()
        server = Server(db).wait_ready()
        try:
            assert server.token is None  # no login link could be stored: it says so, and serves
            assert "no login link" in server.log_path.read_text()
            with server.client(token) as client:
                assert client.get("/api/health").json()["status"] == "ok"
                assert client.get("/api/demos").json()["total"] == 3
                assert client.get("/api/demos/1/download", params={"format": "npz"}).status_code == 200
                for response in (
                        client.patch("/api/demos/1", json={"notes": "x"}),
                        client.delete("/api/demos/1"),
                        client.post("/api/tokens", json={"name": "n", "role": "admin"}),
                        client.post("/api/runs", json={"preset": "BC", "task": "door", "demos": "ids:1"}),
                        client.post("/api/demos/import", data={"task": "door"}, files={
                            "file": ("d.npz", client.get("/api/demos/1/download",
                                                         params={"format": "npz"}).content)})):
                    assert response.status_code == 503, response.text
                    assert "read-only" in response.json()["detail"], response.text
                    assert str(db) in response.json()["detail"]
            report = last_json(dexstudio("db", "check", db=db))
            assert report["ok"] and report["demos"] == 3
        finally:
            server.stop()
    assert Store.open(db).demos.count() == 3


def test_restart_closes_sockets_cleanly_and_studio_clients_start_over(tmp_path):
    import websockets.exceptions
    import websockets.sync.client

    db, token = _database(tmp_path)
    server = Server(db).wait_ready()
    try:
        with server.client(token) as client:
            session = client.post("/api/studio/sessions", json={"input_source": "stream"}).json()["id"]
        url = f"ws://127.0.0.1:{server.port}/ws/studio/{session}?token={token}"
        with websockets.sync.client.connect(url, open_timeout=20) as ws:
            assert json.loads(ws.recv(timeout=20))["type"] == "welcome"
            server.proc.send_signal(signal.SIGTERM)  # a restart: stop, then start again
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=30)
            # A close frame, not a dropped connection: the page's reconnect logic runs.
            assert closed.value.rcvd is not None, closed.value
            assert closed.value.rcvd.code in (1000, 1001, 1012, 4404), closed.value.rcvd
        assert server.proc.wait(timeout=30) == 0 or server.proc.returncode == -signal.SIGTERM
    finally:
        server.stop()
    restarted = Server(db).wait_ready()
    try:
        old = f"ws://127.0.0.1:{restarted.port}/ws/studio/{session}?token={token}"
        with websockets.sync.client.connect(old, open_timeout=20) as ws, \
                pytest.raises(websockets.exceptions.ConnectionClosed) as gone:
            ws.recv(timeout=20)
        assert gone.value.rcvd.code == 4404 and "no such studio session" in gone.value.rcvd.reason
        with restarted.client(token) as client:
            fresh = client.post("/api/studio/sessions", json={"input_source": "stream"})
            assert fresh.status_code == 201
            new_url = f"ws://127.0.0.1:{restarted.port}/ws/studio/{fresh.json()['id']}?token={token}"
            with websockets.sync.client.connect(new_url, open_timeout=20) as ws:
                assert json.loads(ws.recv(timeout=20))["type"] == "welcome"
                ws.send(json.dumps({"type": "ping", "t0": 1.0}))
                while (reply := json.loads(ws.recv(timeout=20)))["type"] != "pong":
                    pass
                assert reply["t0"] == 1.0
            # After a SIGKILL, a connected client is not left hanging either.
            with websockets.sync.client.connect(new_url, open_timeout=20) as ws:
                ws.recv(timeout=20)
                os.killpg(restarted.proc.pid, signal.SIGKILL)
                with pytest.raises(websockets.exceptions.ConnectionClosed):
                    while True:
                        ws.recv(timeout=30)
    finally:
        restarted.proc.wait(timeout=30)
        restarted.stop()
    report = last_json(dexstudio("db", "check", db=db))
    assert report["ok"] and report["integrity"] == "ok"


def test_online_backup_while_the_server_writes(tmp_path):
    import threading

    db, token = _database(tmp_path)
    server = Server(db).wait_ready()
    stop = threading.Event()
    writes = [0]

    def keep_writing() -> None:
        with server.client(token) as client:
            while not stop.is_set():
                if client.patch("/api/demos/1", json={"notes": f"n{writes[0]}"}).status_code == 200:
                    writes[0] += 1

    writer = threading.Thread(target=keep_writing, daemon=True)
    writer.start()
    try:
        time.sleep(0.5)
        backup = tmp_path / "backups" / "copy.sqlite"
        proc = dexstudio("db", "backup", str(backup), db=db)
        result = last_json(proc)
        assert result["ok"] and result["integrity"] == "ok" and result["demos"] == 3
        assert dexstudio("db", "backup", str(backup), db=db, check=False).returncode == 2
        assert last_json(dexstudio("db", "backup", str(backup), "--force", db=db))["ok"]
    finally:
        stop.set()
        writer.join(timeout=30)
        server.stop()
    assert writes[0] > 0
    copy = Store.open(backup)
    assert copy.demos.count() == 3 and copy.tokens.authenticate(token) is not None
    np_arrays = copy.demos.load(2).observations
    copy.close()
    assert np_arrays.shape[1] == 39
    # `db check` finds damage: a demo row whose arrays are gone.
    conn = sqlite3.connect(backup)
    conn.execute("PRAGMA foreign_keys = OFF")
    conn.execute("DELETE FROM demo_data WHERE demo_id = 3")
    conn.commit()
    conn.close()
    damaged = dexstudio("db", "check", db=backup, check=False)
    assert damaged.returncode == 1 and last_json(damaged)["demos_without_arrays"] == [3]
    assert dexstudio("db", "check", db=REPO / "no-such.sqlite", check=False).returncode == 2
