"""Crash rounds for fault-injection tests and `benchmarks/crash.py`: a real `dexstudio serve`
process takes uploads (fast and slow) and studio recording saves, and is SIGKILLed at a random
moment; then the database is checked.

A round: start the server on the database (this is also the restart after the previous
round's kill), check it serves and that a new studio session works, start the load, kill the
server's process group with SIGKILL, and check the file left behind:

* `PRAGMA integrity_check` is "ok" and every demo row has its arrays with a matching checksum
  and length (`backend.store.check`);
* no import is partial: every upload carries a unique tag, and each tag is on all of the
  file's demos or on none;
* every acknowledged write (an import answered 201, a studio save answered 200) is there,
  with the ids and lengths the server reported.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from backend.store import Store
from backend.store.check import check_store
from tests.helpers.server import Server


@dataclass
class RoundResult:
    """What one kill left behind."""

    kill_after_s: float
    integrity: str = ""
    check_ok: bool = False
    problems: dict = field(default_factory=dict)
    acknowledged_imports: int = 0
    acknowledged_saves: int = 0
    acknowledged_lost: list = field(default_factory=list)
    partial_imports: list = field(default_factory=list)
    in_flight_at_kill: int = 0  # requests sent whose answer never came (killed mid-request)
    committed_unacknowledged: int = 0  # imports stored whose 201 the kill swallowed
    slow_upload_bytes_sent: int = 0
    restart_s: float = 0.0
    studio_after_restart: bool = False

    @property
    def ok(self) -> bool:
        return (self.check_ok and not self.acknowledged_lost and not self.partial_imports
                and self.studio_after_restart)

    def to_dict(self) -> dict:
        return {**self.__dict__, "ok": self.ok}


def multipart(fields: dict[str, str], file_name: str, file_bytes: bytes) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    body = b""
    for name, value in fields.items():
        body += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n"
                 f"{value}\r\n").encode()
    body += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; "
             f"filename=\"{file_name}\"\r\nContent-Type: application/octet-stream\r\n\r\n").encode()
    body += file_bytes + f"\r\n--{boundary}--\r\n".encode()
    return body, f"multipart/form-data; boundary={boundary}"


class CrashLoad:
    """Uploads and studio saves against `server` until told to stop (or the server dies)."""

    def __init__(self, server: Server, token: str, upload: bytes, demos_per_upload: int,
                 session_id: str, uploaders: int = 2) -> None:
        self.server = server
        self.token = token
        self.upload = upload
        self.demos_per_upload = demos_per_upload
        self.session_id = session_id
        self.uploaders = uploaders
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.imports: dict[str, list[int]] = {}  # tag → ids, acknowledged
        self.sent_tags: set[str] = set()  # every upload this round started
        self.saves: dict[int, int] = {}  # demo id → steps, acknowledged
        self.in_flight = 0
        self.slow_bytes = 0
        self.threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ load
    def start(self) -> None:
        targets = [self._uploader] * self.uploaders + [self._saver, self._slow_uploader]
        for target in targets:
            thread = threading.Thread(target=target, daemon=True)
            thread.start()
            self.threads.append(thread)

    def join(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=60)

    def _track(self, delta: int) -> None:
        with self.lock:
            self.in_flight += delta

    def _uploader(self) -> None:
        with httpx.Client(base_url=self.server.url, timeout=60,
                          headers={"Authorization": f"Bearer {self.token}"}) as client:
            while not self.stop.is_set():
                tag = f"u-{uuid.uuid4().hex[:12]}"
                body, content_type = multipart({"task": "door", "tags": tag}, "batch.npz",
                                               self.upload)
                self._track(+1)
                with self.lock:
                    self.sent_tags.add(tag)
                try:
                    response = client.post("/api/demos/import", content=body,
                                           headers={"Content-Type": content_type})
                except httpx.HTTPError:
                    return  # the server is gone: this request stays in flight
                self._track(-1)
                if response.status_code == 201:
                    with self.lock:
                        self.imports[tag] = response.json()["ids"]

    def _saver(self) -> None:
        base = f"/api/studio/sessions/{self.session_id}/recording"
        with httpx.Client(base_url=self.server.url, timeout=60,
                          headers={"Authorization": f"Bearer {self.token}"}) as client:
            while not self.stop.is_set():
                try:
                    client.post(f"{base}/start")
                    time.sleep(random.uniform(0.1, 0.3))
                    self._track(+1)
                    response = client.post(f"{base}/save", json={"tags": ["crash-test"]})
                except httpx.HTTPError:
                    return
                self._track(-1)
                if response.status_code == 200:
                    saved = response.json()
                    with self.lock:
                        self.saves[saved["demo_id"]] = saved["steps"]

    def _slow_uploader(self) -> None:
        """A multipart upload that trickles in: it is always mid-upload when the kill comes."""
        body, content_type = multipart({"task": "door", "tags": "slow-upload"}, "slow.npz",
                                       self.upload)
        head = (f"POST /api/demos/import HTTP/1.1\r\nHost: 127.0.0.1:{self.server.port}\r\n"
                f"Authorization: Bearer {self.token}\r\nContent-Type: {content_type}\r\n"
                f"Content-Length: {len(body)}\r\n\r\n").encode()
        try:
            with socket.create_connection(("127.0.0.1", self.server.port), timeout=30) as sock:
                sock.sendall(head)
                self._track(+1)
                step = max(1, len(body) // 400)
                for offset in range(0, len(body) - step, step):  # never the last bytes
                    if self.stop.is_set():
                        return
                    sock.sendall(body[offset:offset + step])
                    self.slow_bytes = offset + step
                    time.sleep(0.02)
        except OSError:
            return


# ====================================================================== rounds
def _wait_dead(server: Server) -> None:
    with contextlib.suppress(ProcessLookupError):  # it may have died already
        os.killpg(server.proc.pid, signal.SIGKILL)
    server.proc.wait(timeout=30)
    server.stop()


def studio_session_works(server: Server, token: str) -> str | None:
    """Create a session and open its keypoint socket; the session id, or None on failure."""
    import websockets.sync.client

    with server.client(token) as client:
        created = client.post("/api/studio/sessions", json={"input_source": "teleop"})
        if created.status_code != 201:
            return None
        session_id = created.json()["id"]
    url = f"ws://127.0.0.1:{server.port}/ws/studio/{session_id}?token={token}"
    with websockets.sync.client.connect(url, open_timeout=20) as ws:
        welcome = json.loads(ws.recv(timeout=20))
    return session_id if welcome.get("type") == "welcome" else None


def check_after_kill(db: Path, load: CrashLoad, result: RoundResult) -> None:
    store = Store.open(db)
    try:
        report = check_store(store)
        result.integrity = report.integrity
        result.check_ok = report.ok
        result.problems = {k: v for k, v in report.to_dict().items()
                           if isinstance(v, list) and v}
        conn = store.database.db.conn
        counts = dict(conn.execute(
            "SELECT value, COUNT(*) FROM demos, json_each(demos.tags) "
            "WHERE value LIKE 'u-%' GROUP BY value").fetchall())
        result.partial_imports = sorted(tag for tag, n in counts.items()
                                        if n != load.demos_per_upload)
        result.committed_unacknowledged = len((load.sent_tags & set(counts)) - set(load.imports))
        lost = []
        for tag, ids in load.imports.items():
            rows = conn.execute(f"SELECT id FROM demos WHERE id IN ({','.join('?' * len(ids))}) "
                                "AND EXISTS (SELECT 1 FROM json_each(demos.tags) WHERE value = ?)",
                                [*ids, tag]).fetchall()
            if len(rows) != len(ids):
                lost.append(f"import {tag}")
        for demo_id, steps in load.saves.items():
            row = conn.execute("SELECT length FROM demos WHERE id = ?", [demo_id]).fetchone()
            if row is None or row[0] != steps:
                lost.append(f"studio demo {demo_id}")
        slow = conn.execute("SELECT COUNT(*) FROM demos, json_each(demos.tags) "
                            "WHERE value = 'slow-upload'").fetchone()[0]
        if slow:
            lost.append(f"{slow} demos of the never-finished slow upload were stored")
        result.acknowledged_lost = lost
        result.acknowledged_imports = len(load.imports)
        result.acknowledged_saves = len(load.saves)
    finally:
        store.close()


def crash_round(db: Path, token: str, upload: bytes, demos_per_upload: int,
                kill_after_s: float) -> RoundResult:
    """Start (restart) the server on `db`, load it, SIGKILL it after `kill_after_s`, check."""
    result = RoundResult(kill_after_s=kill_after_s)
    start = time.perf_counter()
    server = Server(db, workers=0).wait_ready(timeout=120)
    result.restart_s = time.perf_counter() - start
    load: CrashLoad | None = None
    try:
        session_id = studio_session_works(server, token)
        result.studio_after_restart = session_id is not None
        load = CrashLoad(server, token, upload, demos_per_upload, session_id or "none")
        load.start()
        time.sleep(kill_after_s)
        with load.lock:
            result.in_flight_at_kill = load.in_flight
    finally:
        _wait_dead(server)
        if load is not None:
            load.join()
    result.slow_upload_bytes_sent = load.slow_bytes
    check_after_kill(db, load, result)
    return result


def final_restart(db: Path, token: str) -> bool:
    """After the last kill: the server starts, serves and opens a studio session."""
    server = Server(db, workers=0).wait_ready(timeout=120)
    try:
        with server.client(token) as client:
            if client.get("/api/demos").status_code != 200:
                return False
        return studio_session_works(server, token) is not None
    finally:
        server.stop()
