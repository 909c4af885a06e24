"""Local worker processes started by `dexstudio serve` (the embedded default).

Each worker is a separate `dexstudio worker` process on the same database, so a crashed or
killed worker never takes the API down; the supervisor restarts it (and its run resumes from
the last checkpoint once the lease expires). Workers are stopped by their own PIDs.

A worker that dies soon after it started (a broken install, a database it cannot open) would
die again at once: such restarts back off exponentially (1 s, 2 s, 4 s … capped at 60 s), the
reason (exit code and the last lines the worker wrote to stderr) is logged, and `status()`
reports it so the dashboard can show a worker that keeps failing. A worker that ran for a
while before it exited is restarted at once and its failure count starts again.
"""

from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from backend.core.config import Settings

log = logging.getLogger(__name__)

#: Lines of a worker's stderr kept for its status (the rest is passed through to ours).
STDERR_TAIL = 20


@dataclass(frozen=True)
class Backoff:
    """When to restart a worker that exited."""

    base_s: float = 1.0
    """Delay after the first quick failure; doubled for each further one in a row."""
    cap_s: float = 60.0
    """Longest delay between two restarts."""
    min_uptime_s: float = 10.0
    """A worker that exits sooner than this after its start counts as a failed start."""

    def delay(self, consecutive_failures: int) -> float:
        if consecutive_failures <= 0:
            return 0.0
        return min(self.cap_s, self.base_s * 2.0 ** (consecutive_failures - 1))


@dataclass
class WorkerSlot:
    """One of the pool's worker positions and what happened to it."""

    index: int
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    consecutive_failures: int = 0
    last_exit_code: int | None = None
    restart_at: float | None = None
    last_error: list[str] = field(default_factory=list)
    """What the last exited worker wrote to stderr last (kept while the next one starts)."""
    reader: threading.Thread | None = None
    stderr_tail: collections.deque = field(
        default_factory=lambda: collections.deque(maxlen=STDERR_TAIL))


class LocalWorkerPool:
    """Keep `count` worker processes alive until `stop()`.

    `command` replaces the worker command line (tests give one that fails); `clock` and
    `poll_s` are injectable so tests drive `check(now)` without waiting on wall-clock time.
    """

    def __init__(self, settings: Settings, count: int, *,
                 command: Sequence[str] | None = None, backoff: Backoff | None = None,
                 clock: Callable[[], float] = time.monotonic, poll_s: float = 0.5) -> None:
        self.settings = settings
        self.count = count
        self.command = list(command) if command is not None else [
            sys.executable, "-m", "backend.cli", "worker", "--db", str(settings.db),
            "--nice", str(settings.worker_nice)]
        self.backoff = backoff or Backoff()
        self.clock = clock
        self.poll_s = poll_s
        self.slots = [WorkerSlot(i) for i in range(count)]
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._monitor = threading.Thread(target=self._watch, daemon=True, name="worker-pool")

    @property
    def procs(self) -> list[subprocess.Popen]:
        """The live worker processes."""
        return [s.proc for s in self.slots if s.proc is not None and s.proc.poll() is None]

    def _spawn(self, slot: WorkerSlot, now: float) -> None:
        env = {**os.environ, "DEXSTUDIO_DB": str(self.settings.db)}
        proc = subprocess.Popen(self.command, env=env, stderr=subprocess.PIPE, text=True,
                                errors="replace")
        slot.proc, slot.started_at, slot.restart_at = proc, now, None
        slot.stderr_tail.clear()
        slot.reader = threading.Thread(target=self._pass_stderr, args=(proc, slot.stderr_tail),
                                       daemon=True, name=f"worker-{proc.pid}-stderr")
        slot.reader.start()
        log.info("started local worker pid %d", proc.pid)

    @staticmethod
    def _pass_stderr(proc: subprocess.Popen, tail: collections.deque) -> None:
        # Pass the worker's log through to ours and keep its last lines for the status.
        assert proc.stderr is not None
        for line in proc.stderr:
            tail.append(line.rstrip("\n"))
            sys.stderr.write(line)
        proc.stderr.close()

    def start(self, *, monitor: bool = True) -> None:
        now = self.clock()
        with self._lock:
            for slot in self.slots:
                self._spawn(slot, now)
        if self.count and monitor:
            self._monitor.start()

    def _watch(self) -> None:
        while not self._stopping.wait(self.poll_s):
            self.check(self.clock())

    def check(self, now: float) -> None:
        """Schedule the restart of exited workers and start those whose delay has passed."""
        with self._lock:
            if self._stopping.is_set():
                return
            for slot in self.slots:
                proc = slot.proc
                if proc is not None and proc.poll() is not None:
                    self._exited(slot, proc, now)
                elif (proc is not None and slot.consecutive_failures
                      and now - slot.started_at >= self.backoff.min_uptime_s):
                    slot.consecutive_failures = 0  # it has stayed up: recovered
                if slot.proc is None and slot.restart_at is not None and now >= slot.restart_at:
                    slot.restarts += 1
                    self._spawn(slot, now)

    def _exited(self, slot: WorkerSlot, proc: subprocess.Popen, now: float) -> None:
        proc.wait()
        if slot.reader is not None:  # the pipe ends with the process: read its last words
            slot.reader.join(timeout=2.0)
        uptime = now - slot.started_at
        slot.proc, slot.last_exit_code = None, proc.returncode
        slot.last_error = list(slot.stderr_tail)[-5:]
        quick = uptime < self.backoff.min_uptime_s
        slot.consecutive_failures = slot.consecutive_failures + 1 if quick else 0
        delay = self.backoff.delay(slot.consecutive_failures)
        slot.restart_at = now + delay
        reason = slot.stderr_tail[-1] if slot.stderr_tail else "no output on stderr"
        if quick:
            log.error("worker pid %d exited with %s after %.1f s (%d failed starts in a row): "
                      "%s; restarting in %.0f s", proc.pid, proc.returncode, uptime,
                      slot.consecutive_failures, reason, delay)
        else:
            log.warning("worker pid %d exited with %s after %.0f s: %s; restarting", proc.pid,
                        proc.returncode, uptime, reason)

    def status(self, now: float | None = None) -> list[dict[str, Any]]:
        """Per worker: pid, state (`running`, `restarting`, `failing`), restarts, the last exit
        code and stderr lines, and the seconds until the next start."""
        now = self.clock() if now is None else now
        rows = []
        with self._lock:
            for slot in self.slots:
                running = slot.proc is not None and slot.proc.poll() is None
                # A worker that died at its last starts is failing even while its next try
                # runs: that try has not stayed up yet (a fast crash loop is mostly "alive").
                if slot.consecutive_failures >= 2:
                    state = "failing"
                elif running:
                    state = "running"
                else:
                    state = "restarting"
                rows.append({
                    "index": slot.index,
                    "pid": slot.proc.pid if running and slot.proc is not None else None,
                    "state": state,
                    "restarts": slot.restarts,
                    "consecutive_failures": slot.consecutive_failures,
                    "last_exit_code": slot.last_exit_code,
                    "last_error": slot.last_error,
                    "next_start_in_s": (None if slot.restart_at is None
                                        else round(max(0.0, slot.restart_at - now), 1)),
                    "uptime_s": round(now - slot.started_at, 1) if running else None,
                })
        return rows

    def stop(self, timeout: float = 30.0) -> None:
        self._stopping.set()
        with self._lock:
            procs = [s.proc for s in self.slots if s.proc is not None]
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("worker pid %d did not stop in %.0f s; killing it", proc.pid, timeout)
                proc.kill()
                proc.wait()
