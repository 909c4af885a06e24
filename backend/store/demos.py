"""Repository of demonstrations: metadata rows + array blobs, saved atomically.

A demo's metadata row and its arrays are written in one BEGIN IMMEDIATE transaction, so a
crash at any point leaves either the whole demo or nothing. Listing reads only the metadata.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from backend.core.trajectory import Trajectory
from backend.sim.constants import CONTROL_MODES
from backend.store.db import SQLITE_INT_MAX, Database, NotFound, StoreError
from backend.store.formats import decode_arrays, encode_arrays

# "replay": a stored demo's actions re-simulated open-loop from its initial state (demos replay --save)
SOURCES = ("import", "studio", "stream", "webcam", "teleop", "synthetic", "retarget", "policy",
           "replay")
ORDER_COLUMNS = ("id", "created_at", "task", "demonstrator", "source", "length", "score",
                 "success", "success_steps")
TAG_MAX = 64


class DemoValidationError(StoreError, ValueError):
    """Demo metadata or arrays a user must fix (bad task, source, tag...)."""


class DemoInUse(DemoValidationError):
    """A demo that a dataset holds cannot be deleted (datasets are immutable)."""


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass
class DemoMeta:
    """What a demonstration was: who, how, with which assistance."""

    task: str
    demonstrator: str = "unknown"
    source: str = "import"
    control_mode: str = "position"
    pso_enabled: bool = False
    pso_settings: dict[str, Any] = field(default_factory=dict)
    tags: list[str] = field(default_factory=list)
    notes: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    success: bool | None = None  # None: derive from goal_achieved by the task's rule
    recorded_at: str | None = None  # ISO 8601 time it was recorded (an import keeps it); None: now

    def validate(self) -> None:
        from backend.sim.tasks import task_names

        if self.task not in task_names():
            raise DemoValidationError(
                f"unknown task {self.task!r}; expected one of {', '.join(task_names())}")
        if self.source not in SOURCES:
            raise DemoValidationError(
                f"unknown source {self.source!r}; expected one of {', '.join(SOURCES)}")
        if self.control_mode not in CONTROL_MODES:
            raise DemoValidationError(
                f"unknown control_mode {self.control_mode!r}; expected one of "
                f"{', '.join(CONTROL_MODES)}")
        if not self.demonstrator or len(self.demonstrator) > 128:
            raise DemoValidationError("demonstrator must be 1-128 characters")
        check_tags(self.tags)
        if len(self.notes) > 10_000:
            raise DemoValidationError("notes must be at most 10000 characters")
        if self.recorded_at is not None:
            self.recorded_at = _recorded_time(self.recorded_at)


def _recorded_time(value: Any) -> str:
    """An ISO 8601 time with a zone, as the store writes created_at (UTC, milliseconds)."""
    try:
        when = datetime.fromisoformat(str(value))
    except ValueError:
        when = None
    if not isinstance(value, str) or when is None or when.tzinfo is None:
        raise DemoValidationError(f"created_at must be an ISO 8601 time with a zone, e.g. "
                                  f"2026-12-25T10:00:00.000+00:00, got {str(value)[:60]!r}")
    return when.astimezone(UTC).isoformat(timespec="milliseconds")


def check_tags(tags: Iterable[str]) -> list[str]:
    tags = list(tags)
    if len(tags) > 32:
        raise DemoValidationError(f"at most 32 tags, got {len(tags)}")
    for tag in tags:
        if not isinstance(tag, str) or not tag.strip() or len(tag) > TAG_MAX or "," in tag:
            raise DemoValidationError(
                f"bad tag {tag!r}: tags are 1-{TAG_MAX} characters without commas")
    return tags


@dataclass
class DemoRecord:
    """A stored demonstration's metadata (no arrays)."""

    id: int
    task: str
    demonstrator: str
    source: str
    control_mode: str
    pso_enabled: bool
    pso_settings: dict[str, Any]
    pso_steps: int
    length: int
    obs_dim: int
    act_dim: int
    success: bool | None
    success_steps: int
    score: float
    has_keypoints: bool
    init_state: dict[str, list[float]]
    tags: list[str]
    notes: str
    extra: dict[str, Any]
    created_at: str
    quality: dict[str, Any] | None = None  # backend/sim/quality.py's report (None: not computed)
    rating: int | None = None  # a person's 1-5 rating of the take

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> DemoRecord:
        return cls(
            id=row["id"], task=row["task"], demonstrator=row["demonstrator"],
            source=row["source"], control_mode=row["control_mode"],
            pso_enabled=bool(row["pso_enabled"]), pso_settings=json.loads(row["pso_settings"] or "{}"),
            pso_steps=row["pso_steps"] or 0, length=row["length"], obs_dim=row["obs_dim"],
            act_dim=row["act_dim"], success=None if row["success"] is None else bool(row["success"]),
            success_steps=row["success_steps"] or 0, score=row["score"],
            has_keypoints=bool(row["has_keypoints"]), init_state=json.loads(row["init_state"] or "{}"),
            tags=json.loads(row["tags"] or "[]"), notes=row["notes"] or "",
            extra=json.loads(row["extra"] or "{}"), created_at=row["created_at"],
            quality=json.loads(row["quality"]) if row.get("quality") else None,
            rating=row.get("rating"))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class DemoRepository:
    """Demonstrations in the `demos` / `demo_data` tables."""

    def __init__(self, database: Database) -> None:
        self.database = database
        self.datasets: Any = None  # the Store's DatasetRepository (dataset: selectors)

    # ---------------------------------------------------------------- writes
    def typical_jitter(self, task: str, control_mode: str, source: str
                       ) -> tuple[float, int] | None:
        """(median action jitter, count) of the stored demos of this task, control mode and
        source (what a take's jitter is compared with); None when there are none."""
        rows = self.database.db.execute(
            "SELECT json_extract(quality, '$.action_jitter') FROM demos WHERE task = ? AND "
            "control_mode = ? AND source = ? AND quality IS NOT NULL", [task, control_mode,
                                                                        source]).fetchall()
        values = sorted(float(r[0]) for r in rows if r[0] is not None)
        if not values:
            return None
        return float(np.median(values)), len(values)

    def _row(self, traj: Trajectory, meta: DemoMeta,
             typical: tuple[float, int] | None = None) -> dict[str, Any]:
        # Lazily, as default_config: the tasks module loads MuJoCo, which listing demos needs not.
        from backend.sim.quality import take_quality
        from backend.sim.tasks import default_config

        meta.validate()
        if traj.task != meta.task:
            raise DemoValidationError(f"trajectory is for task {traj.task!r}, metadata says {meta.task!r}")
        success = meta.success
        if success is None and traj.goal_achieved is not None:
            success = default_config(meta.task).succeeded(traj.success_steps)
        pso_steps = int(traj.pso_active.sum()) if traj.pso_active is not None else 0
        return {
            "task": meta.task, "demonstrator": meta.demonstrator, "source": meta.source,
            "control_mode": meta.control_mode, "pso_enabled": int(meta.pso_enabled),
            "pso_settings": json.dumps(meta.pso_settings), "pso_steps": pso_steps,
            "length": traj.length, "obs_dim": traj.obs_dim, "act_dim": traj.act_dim,
            "success": None if success is None else int(success),
            "success_steps": traj.success_steps, "score": traj.score,
            "has_keypoints": int(traj.keypoints is not None),
            "init_state": json.dumps({k: np.asarray(v).tolist() for k, v in traj.init_state.items()}),
            "tags": json.dumps(list(meta.tags)), "notes": meta.notes,
            "extra": json.dumps(meta.extra), "created_at": meta.recorded_at or _now(),
            "quality": json.dumps(take_quality(traj, typical_jitter=typical)),
        }

    def add(self, traj: Trajectory, meta: DemoMeta) -> int:
        """Store one demo atomically; returns its id."""
        return self.add_many([(traj, meta)])[0]

    def add_many(self, demos: Sequence[tuple[Trajectory, DemoMeta]]) -> list[int]:
        """Store several demos in one transaction: all of them or none."""
        # One typical per kind of demo, from what is stored before this batch.
        typical: dict[tuple[str, str, str], tuple[float, int] | None] = {}
        for _, meta in demos:
            key = (meta.task, meta.control_mode, meta.source)
            if key not in typical:
                typical[key] = self.typical_jitter(*key)
        prepared = [(self._row(traj, meta, typical[(meta.task, meta.control_mode, meta.source)]),
                     encode_arrays(traj)) for traj, meta in demos]
        ids = []
        with self.database.write() as db:
            for row, blob in prepared:
                cursor = db.conn.execute(
                    f"INSERT INTO demos ({', '.join(row)}) VALUES ({', '.join('?' * len(row))})",
                    list(row.values()))
                demo_id = int(cursor.lastrowid)
                db.conn.execute("INSERT INTO demo_data (demo_id, arrays, sha256) VALUES (?, ?, ?)",
                                (demo_id, blob, hashlib.sha256(blob).hexdigest()))
                ids.append(demo_id)
        return ids

    def update(self, demo_id: int, *, tags: list[str] | None = None,
               notes: str | None = None) -> DemoRecord:
        """Replace a demo's tags and/or notes."""
        changes: dict[str, Any] = {}
        if tags is not None:
            changes["tags"] = json.dumps(check_tags(tags))
        if notes is not None:
            if len(notes) > 10_000:
                raise DemoValidationError("notes must be at most 10000 characters")
            changes["notes"] = notes
        with self.database.write() as db:
            self._require(demo_id)
            if changes:
                assignments = ", ".join(f"{k} = ?" for k in changes)
                db.conn.execute(f"UPDATE demos SET {assignments} WHERE id = ?",
                                [*changes.values(), demo_id])
        return self.get(demo_id)

    def label(self, demo_id: int, *, success: bool | None = None, rating: int | None = None,
              clear_rating: bool = False, who: str = "") -> DemoRecord:
        """Set or correct a demo's success label and/or its 1-5 rating; each change goes
        into its history (old and new value). The arrays never change."""
        if rating is not None and (isinstance(rating, bool) or not isinstance(rating, int)
                                   or not 1 <= rating <= 5):
            raise DemoValidationError(f"rating must be an integer 1-5, got {rating!r}")
        with self.database.write() as db:
            row = self._require(demo_id)
            changes: dict[str, list[Any]] = {}
            if success is not None and bool(success) != (None if row["success"] is None
                                                         else bool(row["success"])):
                changes["success"] = [None if row["success"] is None else bool(row["success"]),
                                      bool(success)]
            if (rating is not None or clear_rating) and rating != row.get("rating"):
                changes["rating"] = [row.get("rating"), rating]
            for column, (_, new) in changes.items():
                value = int(new) if column == "success" else new
                db.conn.execute(f"UPDATE demos SET {column} = ? WHERE id = ?", [value, demo_id])
            if changes:
                self._log(db, demo_id, who, changes)
        return self.get(demo_id)

    def _log(self, db: Any, demo_id: int, who: str, change: dict[str, Any]) -> None:
        db.conn.execute("INSERT INTO demo_history (demo_id, at, who, change) VALUES (?, ?, ?, ?)",
                        [demo_id, _now(), who, json.dumps(change)])

    def history(self, demo_id: int) -> list[dict[str, Any]]:
        """The demo's label changes and trims, oldest first."""
        self._require(demo_id)
        return [{"at": r["at"], "who": r["who"], "change": json.loads(r["change"])}
                for r in self.database.rows("SELECT at, who, change FROM demo_history WHERE "
                                            "demo_id = ? ORDER BY id", [demo_id])]

    def trim(self, demo_id: int, start: int, stop: int, *, who: str = "") -> int:
        """A new demo holding steps [start, stop) of this one (its lineage in
        `extra.trimmed_from`, the original's history says where it went); the original is
        untouched. TrimError (a ValueError) for a cut outside the episode."""
        from backend.sim.trim import TrimError, trim_trajectory

        record = self.get(demo_id)
        try:
            piece = trim_trajectory(self.load(demo_id), start, stop, control=record.control_mode)
        except TrimError as exc:
            raise DemoValidationError(f"demo {demo_id}: {exc}") from exc
        meta = DemoMeta(task=record.task, demonstrator=record.demonstrator,
                        source=record.source, control_mode=record.control_mode,
                        pso_enabled=record.pso_enabled, pso_settings=record.pso_settings,
                        tags=list(record.tags), notes=record.notes,
                        extra={**record.extra, "trimmed_from": {"demo_id": demo_id,
                                                                "start": start, "stop": stop}})
        new_id = self.add(piece, meta)
        with self.database.write() as db:
            self._log(db, demo_id, who, {"trimmed_to": new_id, "start": start, "stop": stop})
            self._log(db, new_id, who, {"trimmed_from": demo_id, "start": start, "stop": stop})
        return new_id

    def recompute_quality(self, ids: Sequence[int] | None = None, *,
                          only_missing: bool = False) -> int:
        """(Re)compute the quality report of the given demos (all if None; with
        `only_missing`, those without one); returns how many were written. The arrays are
        not changed."""
        where = "" if ids is None else f" WHERE id IN ({', '.join('?' * len(ids)) or 'NULL'})"
        rows = self.database.rows(
            f"SELECT id, quality, task, control_mode, source FROM demos{where} ORDER BY id",
            list(ids or []))
        from backend.sim.quality import take_quality

        todo = [r for r in rows if not (only_missing and r["quality"])]
        typical: dict[tuple[str, str, str], tuple[float, int] | None] = {}
        for row in todo:
            key = (row["task"], row["control_mode"], row["source"])
            if key not in typical:  # from the reports as they were before this call
                typical[key] = self.typical_jitter(*key)
        for row in todo:
            demo_id = row["id"]
            report = json.dumps(take_quality(
                self.load(demo_id),
                typical_jitter=typical[(row["task"], row["control_mode"], row["source"])]))
            with self.database.write() as db:
                db.conn.execute("UPDATE demos SET quality = ? WHERE id = ?", [report, demo_id])
        return len(todo)

    def delete(self, demo_id: int) -> None:
        """Delete a demo; DemoInUse (nothing deleted) if a dataset holds it."""
        with self.database.write() as db:
            self._require(demo_id)
            holders = [f"{name}@{version}" for name, version in db.conn.execute(
                "SELECT d.name, d.version FROM dataset_demos x JOIN datasets d "
                "ON d.id = x.dataset_id WHERE x.demo_id = ? ORDER BY d.name, d.version",
                [demo_id]).fetchall()]
            if holders:
                raise DemoInUse(f"demo {demo_id} is in dataset(s) {', '.join(holders)}: "
                                "datasets are immutable, so it cannot be deleted")
            db.conn.execute("DELETE FROM demos WHERE id = ?", (demo_id,))

    # ---------------------------------------------------------------- reads
    def _require(self, demo_id: int) -> dict[str, Any]:
        rows = self.database.rows("SELECT * FROM demos WHERE id = ?", [demo_id])
        if not rows:
            raise NotFound(f"demo {demo_id} does not exist")
        return rows[0]

    def get(self, demo_id: int) -> DemoRecord:
        return DemoRecord.from_row(self._require(demo_id))

    def load(self, demo_id: int) -> Trajectory:
        """The demo's arrays as a Trajectory."""
        record = self.get(demo_id)
        rows = self.database.rows("SELECT arrays FROM demo_data WHERE demo_id = ?",
                                           [demo_id])
        if not rows:
            raise NotFound(f"demo {demo_id} has no stored arrays")
        return decode_arrays(rows[0]["arrays"], record.task)

    def digests(self, ids: Sequence[int]) -> dict[int, str]:
        """SHA-256 of each demo's stored arrays (content identity, e.g. for caches)."""
        if not ids:
            return {}
        rows = self.database.db.execute(
            f"SELECT demo_id, sha256 FROM demo_data WHERE demo_id IN ({', '.join('?' * len(ids))})",
            [int(i) for i in ids]).fetchall()
        return {int(demo_id): digest for demo_id, digest in rows}

    def load_many(self, ids: Sequence[int]) -> list[Trajectory]:
        return [self.load(i) for i in ids]

    def _where(self, *, task: str | None = None, demonstrator: str | None = None,
               source: str | None = None, control_mode: str | None = None,
               pso: bool | None = None, success: bool | None = None,
               tag: str | None = None, created_after: str | None = None,
               created_before: str | None = None, ids: Sequence[int] | None = None,
               verdict: str | None = None) -> tuple[str, list[Any]]:
        clauses, params = [], []
        if verdict is not None:
            from backend.sim.quality import VERDICTS

            if verdict not in VERDICTS:
                raise DemoValidationError(f"unknown quality verdict {verdict[:40]!r}; expected "
                                          f"one of {', '.join(VERDICTS)}")
            clauses.append("json_extract(quality, '$.verdict') = ?")
            params.append(verdict)
        for column, value in (("task", task), ("demonstrator", demonstrator), ("source", source),
                              ("control_mode", control_mode)):
            if value is not None:
                clauses.append(f"{column} = ?")
                params.append(value)
        if pso is not None:
            clauses.append("pso_enabled = ?")
            params.append(int(pso))
        if success is not None:
            clauses.append("success = ?")
            params.append(int(success))
        if tag is not None:
            clauses.append("EXISTS (SELECT 1 FROM json_each(demos.tags) WHERE value = ?)")
            params.append(tag)
        if created_after is not None:
            clauses.append("created_at >= ?")
            params.append(created_after)
        if created_before is not None:
            clauses.append("created_at <= ?")
            params.append(created_before)
        if ids is not None:
            # An id SQLite cannot hold matches nothing (binding it would raise OverflowError).
            ids = [int(i) for i in ids if 0 <= int(i) <= SQLITE_INT_MAX]
            clauses.append(f"id IN ({', '.join('?' * len(ids)) or 'NULL'})")
            params.extend(ids)
        return (" WHERE " + " AND ".join(clauses)) if clauses else "", params

    def list(self, *, limit: int | None = None, offset: int = 0, order_by: str = "id",
             descending: bool = False, **filters: Any) -> list[DemoRecord]:
        """Demos matching the filters (task, demonstrator, source, pso, success, tag,
        created_after, created_before, ids), ordered and paginated."""
        if order_by not in ORDER_COLUMNS:
            raise DemoValidationError(
                f"cannot order by {order_by!r}; expected one of {', '.join(ORDER_COLUMNS)}")
        where, params = self._where(**filters)
        sql = f"SELECT * FROM demos{where} ORDER BY {order_by} {'DESC' if descending else 'ASC'}, id"
        if limit is not None:
            sql += " LIMIT ? OFFSET ?"
            params += [int(limit), int(offset)]
        return [DemoRecord.from_row(r) for r in self.database.rows(sql, params)]

    def count(self, **filters: Any) -> int:
        where, params = self._where(**filters)
        return int(self.database.db.execute(f"SELECT COUNT(*) FROM demos{where}", params).fetchone()[0])

    def summary(self) -> list[dict[str, Any]]:
        """Counts per task and source with success counts (for the overview page)."""
        return self.database.rows(
            "SELECT task, source, COUNT(*) AS demos, SUM(success = 1) AS successes, "
            "SUM(success IS NULL) AS unknown FROM demos GROUP BY task, source ORDER BY task, source")

    def select(self, task: str, selector: str | None = None, *,
               control: str | None = None) -> list[int]:
        """Resolve a demo selector to ids (in id order) for `task`.

        Selectors: None or "all" (every demo of the task), "ids:1,2,3", "tag:NAME",
        "source:NAME", "demonstrator:NAME", "success" (successful demos only),
        "dataset:NAME@VERSION" (or "dataset:NAME", its latest version), "quality:VERDICT"
        (good, trim or re-record: backend/sim/quality.py's verdict). Several may be
        joined with "+" (all must hold), e.g. "source:policy+success".

        `control` (a training run's `TaskConfig.control`): only demos recorded in that MDP
        (their `control_mode`) are selected — a velocity-control demo's observations and
        actions mean nothing to a position-control policy — and ids of the other kind raise.
        """
        filters: dict[str, Any] = {"task": task}
        if control is not None:
            filters["control_mode"] = control
        if selector and selector.strip() not in ("", "all"):
            for part in selector.split("+"):
                kind, _, value = part.strip().partition(":")
                if kind == "ids":
                    try:
                        filters["ids"] = [int(x) for x in value.split(",") if x.strip()]
                    except ValueError as exc:
                        raise DemoValidationError(f"bad demo ids in selector {selector!r}") from exc
                elif kind in ("tag", "source", "demonstrator") and value:
                    filters[kind] = value
                elif kind == "success" and not value:
                    filters["success"] = True
                elif kind == "quality" and value:
                    filters["verdict"] = value
                elif kind == "dataset" and value and self.datasets is not None:
                    dataset = self.datasets.resolve(value)
                    if dataset.task != task:
                        raise DemoValidationError(f"dataset {dataset.reference} holds "
                                                  f"{dataset.task} demos, not {task} demos")
                    filters["ids"] = sorted(set(filters.get("ids", dataset.demo_ids))
                                            & set(dataset.demo_ids))
                else:
                    raise DemoValidationError(
                        f"bad demo selector {part[:80]!r}; use all, ids:1,2, tag:NAME, "
                        "source:NAME, demonstrator:NAME, success, quality:good|trim|re-record "
                        "or dataset:NAME@VERSION (joined with +)")
        ids = [r.id for r in self.list(**filters)]
        if "ids" in filters:
            missing = sorted(set(filters["ids"]) - set(ids))
            other = [r.id for r in self.list(task=task, ids=missing)] if control else []
            problems = []
            if set(missing) - set(other):
                problems.append(f"demo(s) {sorted(set(missing) - set(other))} do not exist or "
                                f"are not {task} demos")
            if other:
                modes = sorted({r.control_mode for r in self.list(ids=other)})
                problems.append(
                    f"demo(s) {other} were recorded with {' and '.join(modes)} control; a run "
                    f"on the {control}-control MDP trains on {control}-control demos (set "
                    f"the task's control to match)")
            if problems:
                raise DemoValidationError("; ".join(problems))
        return ids


class DemonstratorRepository:
    """Per-demonstrator data, e.g. the retargeting calibration."""

    def __init__(self, database: Database) -> None:
        self.database = database

    def set_calibration(self, name: str, calibration: dict[str, Any]) -> None:
        now = _now()
        with self.database.write() as db:
            db.conn.execute(
                "INSERT INTO demonstrators (name, calibration, created_at, updated_at) "
                "VALUES (?, ?, ?, ?) ON CONFLICT(name) DO UPDATE SET "
                "calibration = excluded.calibration, updated_at = excluded.updated_at",
                (name, json.dumps(calibration), now, now))

    def get_calibration(self, name: str) -> dict[str, Any] | None:
        rows = self.database.rows(
            "SELECT calibration FROM demonstrators WHERE name = ?", [name])
        return json.loads(rows[0]["calibration"]) if rows and rows[0]["calibration"] else None

    def names(self) -> list[str]:
        return [r["name"] for r in self.database.rows("SELECT name FROM demonstrators ORDER BY name")]
