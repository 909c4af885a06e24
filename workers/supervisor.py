"""Local worker processes started by `dexstudio serve` (the embedded default).

Each worker is a separate `dexstudio worker` process on the same database, so a crashed or
killed worker never takes the API down; the supervisor restarts it (and its run resumes from
the last checkpoint once the lease expires). Workers are stopped by their own PIDs.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time

from backend.core.config import Settings

log = logging.getLogger(__name__)


class LocalWorkerPool:
    """Keep `count` worker processes alive until `stop()`."""

    def __init__(self, settings: Settings, count: int) -> None:
        self.settings = settings
        self.count = count
        self.procs: list[subprocess.Popen] = []
        self._stopping = threading.Event()
        self._monitor = threading.Thread(target=self._watch, daemon=True, name="worker-pool")

    def _spawn(self) -> subprocess.Popen:
        env = {**os.environ, "DEXSTUDIO_DB": str(self.settings.db)}
        proc = subprocess.Popen([sys.executable, "-m", "backend.cli", "worker", "--db",
                                 str(self.settings.db)], env=env)
        log.info("started local worker pid %d", proc.pid)
        return proc

    def start(self) -> None:
        self.procs = [self._spawn() for _ in range(self.count)]
        if self.count:
            self._monitor.start()

    def _watch(self) -> None:
        while not self._stopping.wait(1.0):
            for i, proc in enumerate(self.procs):
                if proc.poll() is not None and not self._stopping.is_set():
                    log.warning("worker pid %d exited with %s; restarting", proc.pid,
                                proc.returncode)
                    self.procs[i] = self._spawn()

    def stop(self, timeout: float = 30.0) -> None:
        self._stopping.set()
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("worker pid %d did not stop in %.0f s; killing it", proc.pid, timeout)
                proc.kill()
                proc.wait()
