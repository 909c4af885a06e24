"""The suite's file order: heaviest files first, so two xdist workers finish together.

`make test` runs `pytest -n 2 --dist loadfile`: each worker takes one test file at a time
from a queue. xdist orders that queue by the number of tests in a file, which puts the
one-test files that take minutes (the REST fuzzer, the crash tests) last, and one worker
then runs them alone while the other has nothing left. Longest-first is the classic fix for
that tail: here files are ordered by their measured seconds (`tests/durations.json`, per file,
setup to teardown, written by `pytest --record-durations FILE`), and a file the table does not
know yet is estimated from its markers. The table only steers the order; a stale one costs
balance, never a test.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest

TABLE = Path(__file__).resolve().parents[1] / "durations.json"
# Seconds per test when a file is not in the table yet (from the markers' own definitions:
# `slow` is "more than ~20 s"; a browser, server or Ray test starts a process first).
ESTIMATE = {"slow": 30.0, "browser": 10.0, "server": 10.0, "ray": 20.0}
DEFAULT = 0.5


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--record-durations", metavar="FILE", default=None,
                     help="write each test file's total seconds (setup to teardown) to FILE "
                          "as JSON, for tests/durations.json")


def _file_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def _estimate(item: pytest.Item) -> float:
    names = {mark.name for mark in item.iter_markers()}
    return max([ESTIMATE[n] for n in names if n in ESTIMATE], default=DEFAULT)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    try:
        known = json.loads(TABLE.read_text())
    except (OSError, ValueError):
        known = {}
    estimated: dict[str, float] = defaultdict(float)
    first: dict[str, int] = {}
    for index, item in enumerate(items):
        name = _file_of(item.nodeid)
        first.setdefault(name, index)
        estimated[name] += _estimate(item)
    cost = {name: float(known.get(name, estimated[name])) for name in first}

    def key(item: pytest.Item) -> tuple[float, int]:
        # The tests of a file stay together and in their own order.
        name = _file_of(item.nodeid)
        return -cost[name], first[name]

    items.sort(key=key)


_seconds: dict[str, float] = defaultdict(float)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    # On the xdist controller too: the workers' reports reach it with their durations.
    _seconds[_file_of(report.nodeid)] += report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    out = session.config.getoption("--record-durations")
    if out and not hasattr(session.config, "workerinput"):  # the controller writes, once
        table = {name: round(s, 1) for name, s in sorted(_seconds.items(), key=lambda kv: -kv[1])}
        Path(out).write_text(json.dumps(table, indent=1) + "\n")
