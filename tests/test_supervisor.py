"""The local worker pool: a worker that dies at start is restarted with exponential, capped
back-off, the reason is kept, and /api/workers reports it. The clock is injected: nothing here
waits on wall-clock time beyond the child processes' own exits."""

from __future__ import annotations

import sys

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings
from workers.supervisor import Backoff, LocalWorkerPool

FAILING = [sys.executable, "-c",
           "import sys; sys.stderr.write('boom: cannot open the database\\n'); sys.exit(3)"]


def _wait_exited(pool: LocalWorkerPool) -> None:
    for slot in pool.slots:
        if slot.proc is not None:
            slot.proc.wait(timeout=60)


def _started_pool(tmp_path) -> LocalWorkerPool:
    """One failing worker, 1 s → 4 s back-off, started without the monitor thread."""
    pool = LocalWorkerPool(Settings(db=tmp_path / "db.sqlite"), 1, command=FAILING,
                           backoff=Backoff(base_s=1.0, cap_s=4.0, min_uptime_s=10.0),
                           clock=lambda: 0.0)
    pool.start(monitor=False)
    return pool


def test_quick_failures_back_off_exponentially_up_to_the_cap(tmp_path):
    pool = _started_pool(tmp_path)
    try:
        now, delays = 0.0, []
        for _ in range(5):
            _wait_exited(pool)
            pool.check(now)
            slot = pool.slots[0]
            assert slot.proc is None and slot.last_exit_code == 3
            delays.append(slot.restart_at - now)
            pool.check(slot.restart_at - 0.01)  # not yet
            assert slot.proc is None
            now = slot.restart_at
            pool.check(now)  # due: started again
            assert slot.proc is not None
        assert delays == [1.0, 2.0, 4.0, 4.0, 4.0]
        _wait_exited(pool)
        pool.check(now)
        [row] = pool.status(now)
        assert row["state"] == "failing" and row["consecutive_failures"] == 6
        assert row["restarts"] == 5 and row["last_exit_code"] == 3 and row["pid"] is None
        assert row["last_error"] == ["boom: cannot open the database"]
        assert row["next_start_in_s"] == 4.0
    finally:
        pool.stop(timeout=10)


def test_a_worker_that_ran_for_a_while_is_restarted_at_once(tmp_path):
    pool = _started_pool(tmp_path)
    try:
        _wait_exited(pool)
        pool.check(1.0)  # a quick failure: back-off
        assert pool.slots[0].consecutive_failures == 1 and pool.slots[0].proc is None
        pool.check(2.0)  # restarted at t=2
        _wait_exited(pool)
        pool.check(60.0)  # it "ran" 58 s: the count starts again, no delay
        slot = pool.slots[0]
        assert slot.consecutive_failures == 0 and slot.proc is not None
        assert slot.restarts == 2
    finally:
        pool.stop(timeout=10)


def test_the_workers_route_reports_a_failing_worker(tmp_path):
    settings = Settings(db=tmp_path / "db.sqlite", auth=False, workers=1)
    pool = LocalWorkerPool(settings, 1, command=FAILING, clock=lambda: 0.0,
                           backoff=Backoff(base_s=30.0, cap_s=60.0, min_uptime_s=10.0))
    with TestClient(create_app(settings, worker_pool=pool)) as client:
        # The lifespan started the pool and its monitor; the clock stands still at 0, so the
        # restart stays 30 s away whoever (monitor or test) takes the look.
        _wait_exited(pool)
        pool.check(0.0)
        body = client.get("/api/workers").json()
        assert body["supervised"] is True
        [worker] = body["workers"]
        assert worker["state"] == "restarting" and worker["next_start_in_s"] == 30.0
        assert worker["pid"] is None and worker["consecutive_failures"] == 1
        assert worker["last_exit_code"] == 3
        assert worker["last_error"] == ["boom: cannot open the database"]
    no_pool = Settings(db=tmp_path / "other.sqlite", auth=False, workers=0)
    with TestClient(create_app(no_pool)) as client:
        assert client.get("/api/workers").json() == {"supervised": False, "workers": []}


@pytest.mark.server
def test_local_workers_run_at_the_configured_niceness(tmp_path):
    """Training yields the CPU to the studio and the API: `serve`'s workers are niced."""
    import os

    from tests.helpers.server import wait_for

    pool = LocalWorkerPool(Settings(db=tmp_path / "db.sqlite", worker_nice=7), 1)
    assert pool.command[-2:] == ["--nice", "7"]
    pool.start(monitor=False)
    try:
        pid = pool.slots[0].proc.pid
        base = os.getpriority(os.PRIO_PROCESS, os.getpid())
        wait_for(lambda: os.getpriority(os.PRIO_PROCESS, pid) == min(19, base + 7),
                 timeout=120, what="the worker to lower its priority")
    finally:
        pool.stop(timeout=30)


def test_worker_refuses_a_bad_niceness(tmp_path, capsys):
    from backend.cli import main

    assert main(["worker", "--nice", "25", "--db", str(tmp_path / "db.sqlite")]) == 2
    assert "--nice must be in [0, 19], got 25" in capsys.readouterr().err


def test_a_crash_looping_worker_is_failing_even_while_its_next_try_runs(tmp_path):
    """In a fast crash loop the newest try is alive most of the time: it still reads as
    failing, with the last exited try's stderr, until it has stayed up for min_uptime_s."""
    sleeper = [sys.executable, "-c", "import time; time.sleep(120)"]
    pool = LocalWorkerPool(Settings(db=tmp_path / "db.sqlite"), 1, command=sleeper,
                           backoff=Backoff(base_s=1.0, cap_s=4.0, min_uptime_s=10.0),
                           clock=lambda: 0.0)
    pool.start(monitor=False)
    try:
        slot = pool.slots[0]
        slot.consecutive_failures, slot.last_error = 3, ["boom: cannot open the database"]
        [row] = pool.status(5.0)
        assert row["state"] == "failing" and row["pid"] == slot.proc.pid
        assert row["last_error"] == ["boom: cannot open the database"]
        pool.check(9.0)
        assert pool.status(9.0)[0]["state"] == "failing"  # not up for 10 s yet
        pool.check(10.5)
        assert pool.status(10.5)[0]["state"] == "running"  # it stayed up: recovered
    finally:
        pool.stop(timeout=10)
