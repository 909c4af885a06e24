"""The worker: claims runs from the SQLite queue and executes them through a `JobBackend`.

`dexstudio worker --concurrency N` runs N worker processes (each one run at a time). SIGTERM
or SIGINT asks every process to stop: the run in progress stops at its next iteration
boundary and goes back to the queue (it resumes from its checkpoint), then the process exits
with status 0. A worker that dies without that (SIGKILL, crash) leaves a lease that expires;
another worker then resumes the run from its last checkpoint.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
import uuid
from abc import ABC, abstractmethod
from typing import Any

from backend.core.config import Settings
from backend.store import Store, StoreError
from workers.executor import RunContext, execute_local

log = logging.getLogger(__name__)


class JobBackend(ABC):
    """Where a claimed run executes."""

    name: str

    @abstractmethod
    def execute(self, ctx: RunContext) -> str:
        """Execute the run to a terminal state (or release it); returns the outcome."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release backend resources."""


class LocalBackend(JobBackend):
    """Execute in the worker process itself (the default)."""

    name = "local"

    def execute(self, ctx: RunContext) -> str:
        return execute_local(ctx)


def make_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class Worker:
    """Claim → execute → repeat, until stopped."""

    def __init__(self, settings: Settings, backend: JobBackend | None = None,
                 worker_id: str | None = None) -> None:
        self.settings = settings
        self.backend = backend or LocalBackend()
        self.worker_id = worker_id or make_worker_id()
        self.stop_event = threading.Event()
        self.store = Store.open(settings.db, busy_timeout_s=settings.busy_timeout_s)
        # A run may ask for a backend ("local", "ray") or take any worker ("any", the default).
        self.queue_backends = ("any", self.backend.name)

    def stop(self) -> None:
        self.stop_event.set()

    def run_once(self) -> str | None:
        """Claim and execute one run if any is runnable; returns the outcome or None."""
        try:
            run = self.store.runs.claim(self.worker_id, self.settings.lease_seconds,
                                        backends=self.queue_backends)
        except StoreError as exc:
            log.warning("cannot claim a run: %s", exc)
            return None
        if run is None:
            return None
        log.info("worker %s: run %s (%s on %s, attempt %d)", self.worker_id, run.id, run.algo,
                 run.task, run.attempts)
        ctx = RunContext(store=self.store, run=run, worker_id=self.worker_id,
                         lease_seconds=self.settings.lease_seconds,
                         heartbeat_seconds=self.settings.heartbeat_seconds,
                         sampler_threads=self.settings.sampler_threads,
                         stop_event=self.stop_event,
                         video={"episodes": self.settings.run_video_episodes,
                                "camera": self.settings.video_camera,
                                "size": self.settings.video_size,
                                "fps": self.settings.video_fps})
        outcome = self.backend.execute(ctx)
        log.info("worker %s: run %s %s", self.worker_id, run.id, outcome)
        return outcome

    def run_forever(self, poll_seconds: float = 0.5, max_runs: int | None = None) -> None:
        done = 0
        while not self.stop_event.is_set():
            outcome = self.run_once()
            if outcome is None:
                self.stop_event.wait(poll_seconds)
                continue
            done += 1
            if max_runs is not None and done >= max_runs:
                break
        self.backend.close()
        self.store.close()


def _install_stop_handlers(worker: Worker) -> None:
    def handler(signum: int, frame: Any) -> None:
        log.info("worker %s: signal %d, stopping after the current iteration", worker.worker_id,
                 signum)
        worker.stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _child_main(settings_json: str, backend_name: str, backend_options: dict[str, Any]) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = Settings.model_validate_json(settings_json)
    worker = Worker(settings, make_backend(backend_name, **backend_options))
    _install_stop_handlers(worker)
    worker.run_forever()


def make_backend(name: str, **options: Any) -> JobBackend:
    if name == "local":
        return LocalBackend()
    if name == "ray":
        from workers.ray_backend import RayJobBackend

        return RayJobBackend(**options)
    raise ValueError(f"unknown worker backend {name!r}; expected local or ray")


def run_workers(settings: Settings, concurrency: int = 1, backend_name: str = "local",
                backend_options: dict[str, Any] | None = None) -> int:
    """Run `concurrency` worker processes until SIGTERM/SIGINT; returns an exit status."""
    backend_options = backend_options or {}
    if concurrency == 1:
        worker = Worker(settings, make_backend(backend_name, **backend_options))
        _install_stop_handlers(worker)
        worker.run_forever()
        return 0
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_child_main, name=f"dexstudio-worker-{i}",
                         args=(settings.model_dump_json(), backend_name, backend_options))
             for i in range(concurrency)]
    for proc in procs:
        proc.start()
    stopping = threading.Event()

    def forward(signum: int, frame: Any) -> None:
        stopping.set()
        for proc in procs:
            if proc.is_alive() and proc.pid is not None:
                os.kill(proc.pid, signal.SIGTERM)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    while any(p.is_alive() for p in procs):
        for proc in procs:
            proc.join(timeout=0.5)
        if not stopping.is_set():
            time.sleep(0.1)
    return max((p.exitcode or 0) for p in procs)
