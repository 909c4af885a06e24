"""Real server/worker processes for tests: started on 127.0.0.1, stopped by their own PIDs."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dexstudio(*args: str, db: Path | str, check: bool = True, timeout: float = 300,
              env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "backend.cli", *args, "--db", str(db)],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})
    if check and proc.returncode != 0:
        raise AssertionError(f"dexstudio {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc


def last_json(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


def make_token(db: Path | str, role: str = "admin", name: str = "test") -> str:
    return last_json(dexstudio("tokens", "create", "--role", role, "--name", name, db=db))["token"]


class Server:
    """`dexstudio serve` in a subprocess (with `workers` local workers)."""

    def __init__(self, db: Path, workers: int = 0, extra_env: dict | None = None,
                 log_path: Path | None = None) -> None:
        self.db = db
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path or db.with_suffix(f".serve-{self.port}.log")
        # Workers at full priority: a test waits on their runs, and on a loaded machine a
        # niced worker (the product default) could starve behind other processes.
        env = {**os.environ, "DEXSTUDIO_LEASE_SECONDS": "3", "DEXSTUDIO_HEARTBEAT_SECONDS": "0.5",
               "DEXSTUDIO_WORKER_NICE": "0", **(extra_env or {})}
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--db", str(db), "--host", "127.0.0.1",
             "--port", str(self.port), "--workers", str(workers)],
            cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True)
        self.token: str | None = None

    def wait_ready(self, timeout: float = 60) -> Server:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log_path.read_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/api/health", timeout=2).status_code == 200:
                    match = re.search(r"login\?token=(\S+)", self.log_path.read_text())
                    self.token = match.group(1) if match else None
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"server not ready: {self.log_path.read_text()[-3000:]}")

    @property
    def headers(self) -> dict[str, str]:
        """Bearer header of the login token the server printed."""
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def client(self, token: str | None = None) -> httpx.Client:
        token = token or self.token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


class WorkerProcess:
    """`dexstudio worker` in a subprocess."""

    def __init__(self, db: Path, *args: str, extra_env: dict | None = None) -> None:
        env = {**os.environ, "DEXSTUDIO_LEASE_SECONDS": "3", "DEXSTUDIO_HEARTBEAT_SECONDS": "0.5",
               **(extra_env or {})}
        self.log_path = db.with_suffix(f".worker-{time.monotonic_ns()}.log")
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "worker", "--db",
                                      str(db), *args], cwd=REPO, stdout=self._log,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def terminate(self, timeout: float = 60) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.kill()
        self._log.close()


def wait_for(predicate, timeout: float = 120, interval: float = 0.2, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out waiting for {what}")
