"""Experiments: a named sweep (tasks × variants × seeds) stored with the ordinary runs it
queued, so that it lives exactly as long as they do — a worker crash or a server restart
changes nothing, because the queue is the runs table.

`create` writes the experiment and all its runs in one transaction (all or nothing). A run
that trains on another run's frozen reward (a fixed-reward variant) names that run by its
index in the same launch; its `reward_of` gets the source's id here. The report over an
experiment's runs is `backend/store/reports.py`. Must not import FastAPI, torch or the
learning code.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from backend.store.db import Database, NotFound
from backend.store.runs import RunRepository, RunSpec

NAME_MAX = 200


@dataclass
class ExperimentRecord:
    id: int
    name: str
    spec: dict[str, Any]
    owner: str
    created_at: str
    status_counts: dict[str, int] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return sum(self.status_counts.values())

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "runs": self.runs}


@dataclass(frozen=True)
class PlannedRun:
    """One run of an experiment to queue; `reward_source`: index (in the same launch) of
    the run whose frozen learned reward this one trains on."""

    spec: RunSpec
    reward_source: int | None = None


class ExperimentRepository:
    def __init__(self, database: Database) -> None:
        self.database = database

    def create(self, name: str, spec: dict[str, Any], owner: str,
               runs: Sequence[PlannedRun]) -> tuple[int, list[int]]:
        """Store the experiment and queue its runs in one transaction; (id, run ids)."""
        if not isinstance(name, str) or not name.strip() or len(name) > NAME_MAX:
            raise ValueError(f"experiment name must be 1-{NAME_MAX} characters, got {name!r}")
        for i, planned in enumerate(runs):
            if planned.reward_source is not None and not 0 <= planned.reward_source < i:
                raise ValueError(f"run {i} of the experiment takes its reward from run "
                                 f"{planned.reward_source}, which is not queued before it")
        now = datetime.now(UTC).isoformat(timespec="milliseconds")
        with self.database.write() as db:
            cursor = db.conn.execute(
                "INSERT INTO experiments (name, spec, owner, created_at) VALUES (?, ?, ?, ?)",
                [name, json.dumps(spec), owner, now])
            experiment_id = int(cursor.lastrowid)
            ids: list[int] = []
            for planned in runs:
                run = replace(planned.spec, experiment_id=experiment_id)
                if planned.reward_source is not None:
                    run = replace(run, reward_of={**(run.reward_of or {}),
                                                  "run_id": ids[planned.reward_source]})
                ids.append(RunRepository._insert(db, run, {}))
        return experiment_id, ids

    def collect(self, name: str, variants: dict[str, Sequence[int]], owner: str, *,
                description: str = "") -> int:
        """File runs that already exist (trained with `dexstudio train`, or queued one by one)
        as a new experiment, one variant per label, so that they get a report, its figures
        and a place in the scorecard like a launched sweep. Nothing is re-run or copied: the
        runs get the experiment's id and their variant's name. A run that is unknown, named
        twice, or already in an experiment is refused by id, and nothing changes."""
        if not isinstance(name, str) or not name.strip() or len(name) > NAME_MAX:
            raise ValueError(f"experiment name must be 1-{NAME_MAX} characters, got {name!r}")
        if not variants:
            raise ValueError("an experiment needs at least one variant (LABEL=RUN_IDS)")
        ids = [i for members in variants.values() for i in members]
        repeated = sorted({i for i in ids if ids.count(i) > 1})
        if repeated:
            raise ValueError(f"run(s) {repeated} are named more than once")
        if any(not members for members in variants.values()):
            raise ValueError("every variant needs at least one run")
        now = datetime.now(UTC).isoformat(timespec="milliseconds")
        with self.database.write() as db:
            marks = ", ".join("?" * len(ids))
            found = {r[0]: r for r in db.conn.execute(
                f"SELECT id, task, seed, algo, preset, experiment_id FROM runs WHERE id IN "
                f"({marks})", ids).fetchall()}
            missing = sorted(set(ids) - set(found))
            if missing:
                raise NotFound(f"run(s) {missing} do not exist")
            taken = sorted(i for i in ids if found[i][5] is not None)
            if taken:
                raise ValueError(f"run(s) {taken} already belong to an experiment "
                                 f"({sorted({found[i][5] for i in taken})})")
            spec = {
                "name": name, "description": description, "collected": True,
                "tasks": sorted({found[i][1] for i in ids}),
                "seeds": sorted({found[i][2] for i in ids if found[i][2] is not None}),
                "variants": [{"name": label, "runs": list(members),
                              "algo": found[members[0]][3], "preset": found[members[0]][4]}
                             for label, members in variants.items()],
            }
            cursor = db.conn.execute(
                "INSERT INTO experiments (name, spec, owner, created_at) VALUES (?, ?, ?, ?)",
                [name, json.dumps(spec), owner, now])
            experiment_id = int(cursor.lastrowid)
            for label, members in variants.items():
                db.conn.execute(
                    f"UPDATE runs SET experiment_id = ?, variant = ? WHERE id IN "
                    f"({', '.join('?' * len(members))})", [experiment_id, label, *members])
        return experiment_id

    def _counts(self, ids: Sequence[int]) -> dict[int, dict[str, int]]:
        counts: dict[int, Counter] = {i: Counter() for i in ids}
        if ids:
            for experiment_id, status, n in self.database.db.execute(
                    f"SELECT experiment_id, status, COUNT(*) FROM runs WHERE experiment_id IN "
                    f"({', '.join('?' * len(ids))}) GROUP BY experiment_id, status",
                    list(ids)).fetchall():
                counts[experiment_id][status] = n
        return {i: dict(c) for i, c in counts.items()}

    @staticmethod
    def _record(row: dict[str, Any], counts: dict[str, int]) -> ExperimentRecord:
        return ExperimentRecord(id=row["id"], name=row["name"], spec=json.loads(row["spec"]),
                                owner=row["owner"] or "", created_at=row["created_at"],
                                status_counts=counts)

    def get(self, experiment_id: int) -> ExperimentRecord:
        rows = self.database.rows("SELECT * FROM experiments WHERE id = ?", [experiment_id])
        if not rows:
            raise NotFound(f"experiment {experiment_id} does not exist")
        return self._record(rows[0], self._counts([experiment_id])[experiment_id])

    def list(self, *, limit: int = 200, offset: int = 0) -> list[ExperimentRecord]:
        """Newest first, with the status counts of their runs."""
        rows = self.database.rows("SELECT * FROM experiments ORDER BY id DESC LIMIT ? OFFSET ?",
                                  [int(limit), int(offset)])
        counts = self._counts([r["id"] for r in rows])
        return [self._record(r, counts[r["id"]]) for r in rows]

    def find(self, name: str) -> list[ExperimentRecord]:
        """Experiments of this name, oldest first (the benchmark reuses one)."""
        rows = self.database.rows("SELECT * FROM experiments WHERE name = ? ORDER BY id", [name])
        counts = self._counts([r["id"] for r in rows])
        return [self._record(r, counts[r["id"]]) for r in rows]
