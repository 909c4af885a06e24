"""Training runs: the durable queue and the record (status, leases, metrics, artifacts, logs).

Queue protocol (every step one BEGIN IMMEDIATE transaction):
- `claim` hands a worker the oldest queued run, or a running run whose lease expired (its
  worker died). Metrics after the run's last checkpoint are deleted at that moment: the
  resumed run recomputes those iterations, so none are duplicated and none before the
  checkpoint are lost.
- Every later write by the worker (`heartbeat`, `add_metrics`, `save_checkpoint`, `finish`)
  is fenced on `worker_id`: a worker whose lease was taken over gets `LeaseLost` and must stop,
  so two workers never both record one run.
- Cancellation is a flag the worker reads at each heartbeat/metric write (within one
  iteration); a queued run is cancelled at once.
- A fixed-reward run (`reward_of` = {"run_id": source, ...}) is not claimed while its source
  run is queued or running: an experiment queues the training run and the run that trains on
  its frozen reward together, and the second starts once the first has finished — or, when
  it asked for a checkpoint (`reward_of.iteration`), as soon as the source has kept its
  learned reward at that iteration, while the source trains on.
- A run recorded from a researcher's own script (`create_recorded`, backend "external") is
  created running, held by its client id exactly as a worker holds a claimed run, and never
  claimed by a worker; if its client stops renewing the lease, the next claim marks it failed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

from backend.store.db import SQLITE_INT_MAX, Database, NotFound, StoreError
from backend.store.demos import check_tags

STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})
MAX_ATTEMPTS = 5
EXTERNAL = "external"  # the backend of runs a client records itself
NOTES_MAX = 10_000


class LeaseLost(StoreError):
    """The worker no longer holds this run (lease expired and reclaimed, or run finished)."""


class RunStateError(StoreError):
    """An operation that the run's current status does not allow (e.g. cancel a finished run)."""


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass
class RunSpec:
    """What to run: everything needed to reproduce it."""

    algo: str
    task: str
    config: dict[str, Any]
    seed: int
    demo_ids: list[int]
    iterations: int
    group_id: str
    demo_selector: str | None = None
    preset: str | None = None
    task_overrides: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    owner: str = ""
    backend: str = "any"  # any | local | ray | external
    tags: list[str] = field(default_factory=list)
    notes: str = ""
    experiment_id: int | None = None
    variant: str = ""
    #: fixed-reward runs: {"run_id": the AIRL/GAIL run, "iteration": its checkpoint or None
    #: for the last}; completed by the worker with what it resolved (see `set_reward_of`).
    reward_of: dict[str, Any] | None = None


def check_notes(notes: str) -> str:
    if not isinstance(notes, str) or len(notes) > NOTES_MAX:
        raise ValueError(f"notes must be a string of at most {NOTES_MAX} characters")
    return notes


@dataclass
class RunRecord:
    id: int
    name: str
    algo: str
    task: str
    preset: str | None
    config: dict[str, Any]
    task_overrides: dict[str, Any]
    demo_selector: str | None
    demo_ids: list[int]
    seed: int
    group_id: str
    status: str
    backend: str
    owner: str
    worker_id: str | None
    lease_expires_at: float | None
    heartbeat_at: float | None
    attempts: int
    cancel_requested: bool
    iterations: int
    iteration: int
    checkpoint_iteration: int
    best_success: float | None
    last_success: float | None
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    updated_at: str | None
    tags: list[str] = field(default_factory=list)
    notes: str = ""
    experiment_id: int | None = None
    variant: str = ""
    reward_of: dict[str, Any] | None = None

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> RunRecord:
        values = dict(row)
        for key in ("config", "task_overrides"):
            values[key] = json.loads(values[key] or "{}")
        values["reward_of"] = json.loads(values["reward_of"]) if values.get("reward_of") else None
        values["variant"] = values.get("variant") or ""
        values["demo_ids"] = json.loads(values["demo_ids"] or "[]")
        values["tags"] = json.loads(values.get("tags") or "[]")
        values["notes"] = values.get("notes") or ""
        values["cancel_requested"] = bool(values["cancel_requested"])
        values["attempts"] = values["attempts"] or 0
        values["name"] = values["name"] or ""
        values["owner"] = values["owner"] or ""
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def progress(self) -> float:
        return 0.0 if self.iterations <= 0 else min(1.0, (self.iteration + 1) / self.iterations)


class RunRepository:
    def __init__(self, database: Database) -> None:
        self.database = database

    # ---------------------------------------------------------------- creation
    def create_many(self, specs: Sequence[RunSpec]) -> list[int]:
        """Queue runs in one transaction (a launch with several seeds is all-or-nothing)."""
        with self.database.write() as db:
            return [self._insert(db, spec, {}) for spec in specs]

    def create_recorded(self, spec: RunSpec, client_id: str, lease_seconds: float) -> int:
        """A run that a client records itself (its own training script, or `dexstudio train`
        in the foreground): created running and held by `client_id` — the client then writes
        metrics, artifacts and the end with the same fenced calls as a worker."""
        now = time.time()
        with self.database.write() as db:
            run_id = self._insert(db, spec, {
                "backend": EXTERNAL, "status": "running", "worker_id": client_id,
                "lease_expires_at": now + lease_seconds, "heartbeat_at": now, "attempts": 1,
                "started_at": _now_iso()})
            self._log(db, run_id, "info", f"recorded by {client_id}")
        return run_id

    @staticmethod
    def _insert(db: Any, spec: RunSpec, overrides: dict[str, Any]) -> int:
        now = _now_iso()
        row = {
            "name": spec.name, "algo": spec.algo, "task": spec.task, "preset": spec.preset,
            "config": json.dumps(spec.config), "task_overrides": json.dumps(spec.task_overrides),
            "demo_selector": spec.demo_selector, "demo_ids": json.dumps(list(spec.demo_ids)),
            "seed": int(spec.seed), "group_id": spec.group_id, "status": "queued",
            "backend": spec.backend, "owner": spec.owner, "attempts": 0,
            "cancel_requested": 0, "iterations": int(spec.iterations), "iteration": -1,
            "checkpoint_iteration": -1, "created_at": now, "updated_at": now,
            "tags": json.dumps(check_tags(spec.tags)), "notes": check_notes(spec.notes),
            "experiment_id": spec.experiment_id, "variant": spec.variant,
            "reward_of": None if spec.reward_of is None else json.dumps(spec.reward_of),
            **overrides,
        }
        cursor = db.conn.execute(
            f"INSERT INTO runs ({', '.join(row)}) VALUES ({', '.join('?' * len(row))})",
            list(row.values()))
        return int(cursor.lastrowid)

    # ---------------------------------------------------------------- reads
    def get(self, run_id: int) -> RunRecord:
        rows = self.database.rows("SELECT * FROM runs WHERE id = ?", [run_id])
        if not rows:
            raise NotFound(f"run {run_id} does not exist")
        return RunRecord.from_row(rows[0])

    def list(self, *, status: str | None = None, algo: str | None = None, task: str | None = None,
             group_id: str | None = None, ids: Sequence[int] | None = None,
             tag: str | None = None, search: str | None = None,
             experiment_id: int | None = None,
             limit: int | None = None, offset: int = 0, descending: bool = True) -> list[RunRecord]:
        """Runs matching every filter given; `tag`: runs carrying that tag, `search`: a
        case-insensitive substring of the name."""
        clauses, params = [], []
        for column, value in (("status", status), ("algo", algo), ("task", task),
                              ("group_id", group_id), ("experiment_id", experiment_id)):
            if value is not None:
                clauses.append(f"{column} = ?")
                params.append(value)
        if ids is not None:
            # An id SQLite cannot hold matches nothing (binding it would raise OverflowError).
            ids = [int(i) for i in ids if 0 <= int(i) <= SQLITE_INT_MAX]
            clauses.append(f"id IN ({', '.join('?' * len(ids)) or 'NULL'})")
            params.extend(ids)
        if tag is not None:
            clauses.append("EXISTS (SELECT 1 FROM json_each(runs.tags) WHERE value = ?)")
            params.append(tag)
        if search:
            escaped = search.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            clauses.append("name LIKE ? ESCAPE '\\'")  # LIKE is case-insensitive for ASCII
            params.append(f"%{escaped}%")
        sql = "SELECT * FROM runs" + (" WHERE " + " AND ".join(clauses) if clauses else "")
        sql += f" ORDER BY id {'DESC' if descending else 'ASC'}"
        if limit is not None:
            sql += " LIMIT ? OFFSET ?"
            params += [int(limit), int(offset)]
        return [RunRecord.from_row(r) for r in self.database.rows(sql, params)]

    def count_active(self, owner: str) -> int:
        """Queued or running runs launched by `owner` (for the per-token cap)."""
        return int(self.database.db.execute(
            "SELECT COUNT(*) FROM runs WHERE owner = ? AND status IN ('queued', 'running')",
            [owner]).fetchone()[0])

    def metrics(self, run_id: int, after_iteration: int = -1) -> list[dict[str, Any]]:
        """Metric rows (iteration order) with iteration > after_iteration."""
        rows = self.database.db.execute(
            "SELECT iteration, data FROM run_metrics WHERE run_id = ? AND iteration > ? "
            "ORDER BY iteration", [run_id, after_iteration]).fetchall()
        return [{**json.loads(data), "iteration": iteration} for iteration, data in rows]

    def metric_times(self, run_ids: Sequence[int], since: float) -> list[float]:
        """When (epoch seconds, ascending) the runs' stored iterations were written, from
        `since` on: a sweep's recent pace."""
        rows = self.database.db.execute(
            "SELECT created_at FROM run_metrics WHERE run_id IN (SELECT value FROM json_each(?)) "
            "AND created_at >= ? ORDER BY created_at",
            [json.dumps([int(i) for i in run_ids]), since]).fetchall()
        return [float(t) for (t,) in rows]

    def logs(self, run_id: int, after_id: int = 0, limit: int = 10_000) -> list[dict[str, Any]]:
        return self.database.rows(
            "SELECT id, ts, level, message FROM run_logs WHERE run_id = ? AND id > ? "
            "ORDER BY id LIMIT ?", [run_id, after_id, limit])

    def get_artifact(self, run_id: int, kind: str, iteration: int | None = None
                     ) -> tuple[bytes, dict[str, Any], int]:
        """(data, meta, iteration) of an artifact; the latest iteration if none is given."""
        if iteration is None:
            rows = self.database.db.execute(
                "SELECT data, meta, iteration FROM run_artifacts WHERE run_id = ? AND kind = ? "
                "ORDER BY iteration DESC LIMIT 1", [run_id, kind]).fetchall()
        else:
            rows = self.database.db.execute(
                "SELECT data, meta, iteration FROM run_artifacts WHERE run_id = ? AND kind = ? "
                "AND iteration = ?", [run_id, kind, iteration]).fetchall()
        if not rows:
            what = kind.replace("_", " ") + ("" if iteration is None else f" at iteration {iteration}")
            raise NotFound(f"run {run_id} has no {what}")
        data, meta, it = rows[0]
        return data, json.loads(meta or "{}"), it

    def artifact_iterations(self, run_id: int, kind: str) -> list[int]:
        return [r[0] for r in self.database.db.execute(
            "SELECT iteration FROM run_artifacts WHERE run_id = ? AND kind = ? ORDER BY iteration",
            [run_id, kind]).fetchall()]

    def versions(self, run_id: int) -> tuple[int, str | None]:
        """(newest metric iteration, updated_at) — cheap poll for change feeds."""
        row = self.database.db.execute(
            "SELECT (SELECT COALESCE(MAX(iteration), -1) FROM run_metrics WHERE run_id = ?), "
            "updated_at FROM runs WHERE id = ?", [run_id, run_id]).fetchone()
        if row is None:
            raise NotFound(f"run {run_id} does not exist")
        return int(row[0]), row[1]

    # ---------------------------------------------------------------- queue
    def claim(self, worker_id: str, lease_seconds: float, *,
              backends: Sequence[str] = ("any", "local"),
              now: float | None = None) -> RunRecord | None:
        """Atomically take the next runnable run (queued, or running with an expired lease)."""
        now = time.time() if now is None else now
        marks = ", ".join("?" * len(backends))
        with self.database.write() as db:
            self._expire_recorded(db, now)
            while True:
                # A fixed-reward run waits while its source trains, unless it asked for a
                # checkpoint whose reward the source has already kept (reward_model
                # artifacts stay; the checkpoint itself is replaced as training goes on).
                row = db.conn.execute(
                    f"SELECT id, status, attempts, checkpoint_iteration FROM runs "
                    f"WHERE backend IN ({marks}) AND (status = 'queued' OR "
                    f"(status = 'running' AND lease_expires_at < ?)) AND NOT EXISTS "
                    f"(SELECT 1 FROM runs AS src WHERE src.id = "
                    f"json_extract(runs.reward_of, '$.run_id') AND "
                    f"src.status IN ('queued', 'running') AND NOT EXISTS "
                    f"(SELECT 1 FROM run_artifacts AS a WHERE a.run_id = src.id AND "
                    f"a.kind = 'reward_model' AND "
                    f"a.iteration = json_extract(runs.reward_of, '$.iteration'))) "
                    f"ORDER BY id LIMIT 1",
                    [*backends, now]).fetchone()
                if row is None:
                    return None
                run_id, status, attempts, checkpoint_iteration = row
                if status == "running" and attempts >= MAX_ATTEMPTS:
                    db.conn.execute(
                        "UPDATE runs SET status = 'failed', finished_at = ?, updated_at = ?, "
                        "worker_id = NULL, error = ? WHERE id = ?",
                        [_now_iso(), _now_iso(),
                         f"its worker stopped {attempts} times without finishing; giving up",
                         run_id])
                    continue
                # Iterations after the checkpoint will be recomputed by the resumed run.
                db.conn.execute("DELETE FROM run_metrics WHERE run_id = ? AND iteration > ?",
                                [run_id, checkpoint_iteration])
                db.conn.execute(
                    "UPDATE runs SET status = 'running', worker_id = ?, lease_expires_at = ?, "
                    "heartbeat_at = ?, attempts = attempts + 1, iteration = ?, "
                    "started_at = COALESCE(started_at, ?), updated_at = ? WHERE id = ?",
                    [worker_id, now + lease_seconds, now, checkpoint_iteration, _now_iso(),
                     _now_iso(), run_id])
                if status == "running":
                    self._log(db, run_id, "warning",
                              f"previous worker's lease expired; {worker_id} resumes from "
                              f"{'the start' if checkpoint_iteration < 0 else f'iteration {checkpoint_iteration}'}")
                break
        return self.get(run_id)

    def _expire_recorded(self, db: Any, now: float) -> None:
        """Recorded runs whose client stopped renewing the lease cannot be resumed by a
        worker: they fail, with what the client sent kept."""
        expired = [r[0] for r in db.conn.execute(
            "SELECT id FROM runs WHERE backend = ? AND status = 'running' AND "
            "lease_expires_at < ?", [EXTERNAL, now]).fetchall()]
        for run_id in expired:
            db.conn.execute(
                "UPDATE runs SET status = 'failed', finished_at = ?, updated_at = ?, "
                "lease_expires_at = NULL, error = ? WHERE id = ?",
                [_now_iso(), _now_iso(), "its client stopped reporting before finishing the "
                                         "run (lease expired)", run_id])

    def _fence(self, db: Any, run_id: int, worker_id: str, lease_seconds: float,
               extra_sql: str = "", extra_params: Sequence[Any] = ()) -> bool:
        """Renew the lease iff `worker_id` still holds the run; returns cancel_requested."""
        now = time.time()
        cursor = db.conn.execute(
            f"UPDATE runs SET lease_expires_at = ?, heartbeat_at = ?, updated_at = ?{extra_sql} "
            "WHERE id = ? AND worker_id = ? AND status = 'running'",
            [now + lease_seconds, now, _now_iso(), *extra_params, run_id, worker_id])
        if cursor.rowcount == 0:
            raise LeaseLost(f"worker {worker_id} no longer holds run {run_id}")
        return bool(db.conn.execute("SELECT cancel_requested FROM runs WHERE id = ?",
                                    [run_id]).fetchone()[0])

    def heartbeat(self, run_id: int, worker_id: str, lease_seconds: float) -> bool:
        """Renew the lease; returns whether cancellation was requested. Raises LeaseLost."""
        with self.database.write() as db:
            return self._fence(db, run_id, worker_id, lease_seconds)

    def add_metrics(self, run_id: int, worker_id: str, iteration: int, data: dict[str, Any],
                    lease_seconds: float) -> bool:
        """Record one iteration's metrics (fenced); returns whether cancellation was requested."""
        success = data.get("success_rate")
        with self.database.write() as db:
            cancel = self._fence(
                db, run_id, worker_id, lease_seconds,
                ", iteration = ?, last_success = ?, best_success = "
                "CASE WHEN ? IS NULL THEN best_success ELSE MAX(COALESCE(best_success, ?), ?) END",
                [iteration, success, success, success, success])
            db.conn.execute("INSERT INTO run_metrics (run_id, iteration, data, created_at) "
                            "VALUES (?, ?, ?, ?)",
                            [run_id, iteration, json.dumps(data, allow_nan=False), time.time()])
        return cancel

    def save_checkpoint(self, run_id: int, worker_id: str, iteration: int, data: bytes,
                        lease_seconds: float) -> None:
        """Replace the run's checkpoint (only the latest is kept)."""
        with self.database.write() as db:
            self._fence(db, run_id, worker_id, lease_seconds, ", checkpoint_iteration = ?",
                        [iteration])
            db.conn.execute("DELETE FROM run_artifacts WHERE run_id = ? AND kind = 'checkpoint'",
                            [run_id])
            db.conn.execute(
                "INSERT INTO run_artifacts (run_id, kind, iteration, data, meta, created_at) "
                "VALUES (?, 'checkpoint', ?, ?, '{}', ?)", [run_id, iteration, data, _now_iso()])

    def put_artifact(self, run_id: int, worker_id: str, kind: str, iteration: int, data: bytes,
                     meta: dict[str, Any], lease_seconds: float, *, replace_kind: bool = False) -> None:
        """Store an artifact (policy_final, policy_best, reward_map...), fenced on the worker."""
        with self.database.write() as db:
            self._fence(db, run_id, worker_id, lease_seconds)
            if replace_kind:
                db.conn.execute("DELETE FROM run_artifacts WHERE run_id = ? AND kind = ?",
                                [run_id, kind])
            db.conn.execute(
                "INSERT OR REPLACE INTO run_artifacts (run_id, kind, iteration, data, meta, "
                "created_at) VALUES (?, ?, ?, ?, ?, ?)",
                [run_id, kind, iteration, data, json.dumps(meta), _now_iso()])

    def set_reward_of(self, run_id: int, worker_id: str, reward_of: dict[str, Any],
                      lease_seconds: float) -> None:
        """Record (fenced) what a fixed-reward run resolved its reward to: the source run's
        iteration actually used and a description of the reward."""
        with self.database.write() as db:
            self._fence(db, run_id, worker_id, lease_seconds, ", reward_of = ?",
                        [json.dumps(reward_of)])

    def reward_source(self, run_id: int, iteration: int | None = None
                      ) -> tuple[str, bytes, int]:
        """(kind, data, iteration) of the learned reward a run left at `iteration` (None:
        its last): the `reward_model` artifact written at each checkpoint of AIRL/GAIL
        runs, else — for the last iteration, or runs from before those artifacts existed —
        the run's checkpoint (only its latest is kept)."""
        if iteration is None:
            stored = self.artifact_iterations(run_id, "reward_model")
            checkpoint = self.artifact_iterations(run_id, "checkpoint")
            if stored and (not checkpoint or stored[-1] >= checkpoint[-1]):
                return ("reward_model", *self._artifact_pair(run_id, "reward_model", stored[-1]))
            if checkpoint:
                return ("checkpoint", *self._artifact_pair(run_id, "checkpoint", checkpoint[-1]))
            raise NotFound(f"run {run_id} has no checkpoint to take a learned reward from")
        if iteration in self.artifact_iterations(run_id, "reward_model"):
            return ("reward_model", *self._artifact_pair(run_id, "reward_model", iteration))
        if iteration in self.artifact_iterations(run_id, "checkpoint"):
            return ("checkpoint", *self._artifact_pair(run_id, "checkpoint", iteration))
        available = self.reward_iterations(run_id)
        raise NotFound(f"run {run_id} has no learned reward at iteration {iteration}; it has "
                       f"one at {', '.join(map(str, available)) or 'no iteration'}")

    def reward_iterations(self, run_id: int) -> list[int]:
        """The iterations `reward_source` can take a learned reward from (AIRL/GAIL runs:
        each checkpoint's `reward_model`, and the latest checkpoint), ascending."""
        return sorted(set(self.artifact_iterations(run_id, "reward_model"))
                      | set(self.artifact_iterations(run_id, "checkpoint")))

    def _artifact_pair(self, run_id: int, kind: str, iteration: int) -> tuple[bytes, int]:
        data, _, it = self.get_artifact(run_id, kind, iteration)
        return data, it

    def finish(self, run_id: int, worker_id: str, status: str, error: str | None = None) -> None:
        if status not in TERMINAL:
            raise ValueError(f"finish status must be one of {sorted(TERMINAL)}, got {status!r}")
        with self.database.write() as db:
            cursor = db.conn.execute(
                "UPDATE runs SET status = ?, error = ?, finished_at = ?, updated_at = ?, "
                "lease_expires_at = NULL WHERE id = ? AND worker_id = ? AND status = 'running'",
                [status, error, _now_iso(), _now_iso(), run_id, worker_id])
            if cursor.rowcount == 0:
                raise LeaseLost(f"worker {worker_id} no longer holds run {run_id}")

    def release(self, run_id: int, worker_id: str) -> None:
        """Give a running run back to the queue (worker shutting down); it resumes from its
        checkpoint on the next claim."""
        with self.database.write() as db:
            db.conn.execute(
                "UPDATE runs SET status = 'queued', worker_id = NULL, lease_expires_at = NULL, "
                "updated_at = ? WHERE id = ? AND worker_id = ? AND status = 'running'",
                [_now_iso(), run_id, worker_id])
            db.conn.execute("DELETE FROM run_metrics WHERE run_id = ? AND iteration > "
                            "(SELECT checkpoint_iteration FROM runs WHERE id = ?)", [run_id, run_id])
            db.conn.execute("UPDATE runs SET iteration = checkpoint_iteration WHERE id = ? AND "
                            "status = 'queued'", [run_id])
            self._log(db, run_id, "info", f"{worker_id} shut down; run re-queued")

    # ---------------------------------------------------------------- user actions
    def request_cancel(self, run_id: int) -> RunRecord:
        with self.database.write() as db:
            record = self.get(run_id)
            if record.status in TERMINAL:
                raise RunStateError(f"run {run_id} is already {record.status}")
            if record.status == "queued":
                db.conn.execute(
                    "UPDATE runs SET status = 'cancelled', cancel_requested = 1, finished_at = ?, "
                    "updated_at = ? WHERE id = ?", [_now_iso(), _now_iso(), run_id])
            else:
                db.conn.execute("UPDATE runs SET cancel_requested = 1, updated_at = ? WHERE id = ?",
                                [_now_iso(), run_id])
            self._log(db, run_id, "info", "cancellation requested")
        return self.get(run_id)

    def update_info(self, run_id: int, *, name: str | None = None,
                    tags: Sequence[str] | None = None, notes: str | None = None) -> RunRecord:
        """Rename a run, replace its tags and/or its notes (any status)."""
        changes: dict[str, Any] = {}
        if name is not None:
            if len(name) > 200:
                raise ValueError("name must be at most 200 characters")
            changes["name"] = name
        if tags is not None:
            changes["tags"] = json.dumps(check_tags(tags))
        if notes is not None:
            changes["notes"] = check_notes(notes)
        with self.database.write() as db:
            self.get(run_id)
            if changes:
                assignments = ", ".join(f"{k} = ?" for k in changes)
                db.conn.execute(f"UPDATE runs SET {assignments}, updated_at = ? WHERE id = ?",
                                [*changes.values(), _now_iso(), run_id])
        return self.get(run_id)

    def delete(self, run_id: int) -> None:
        with self.database.write() as db:
            record = self.get(run_id)
            if record.status == "running":
                raise RunStateError(f"run {run_id} is running; cancel it before deleting")
            db.conn.execute("DELETE FROM runs WHERE id = ?", [run_id])

    # ---------------------------------------------------------------- logs
    @staticmethod
    def _log(db: Any, run_id: int, level: str, message: str) -> None:
        db.conn.execute("INSERT INTO run_logs (run_id, ts, level, message) VALUES (?, ?, ?, ?)",
                        [run_id, time.time(), level, message[:10_000]])

    def log(self, run_id: int, level: str, message: str) -> None:
        with self.database.write() as db:
            self._log(db, run_id, level, message)
