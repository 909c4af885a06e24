"""Datasets: named, versioned, immutable sets of demos that runs can cite.

A tag selection can change under a run (a demo tagged later joins it); a dataset cannot. Each
`create` of a name makes its next version, holding exactly the demo ids the selector chose
then, with a content hash over every demo's id, array digest (the stored sha256) and the
metadata training reads, so two datasets with the same hash trained on the same data. A run
names `dataset:NAME@VERSION` (or `dataset:NAME`, pinned to the latest version at launch) as
its demos. A demo that a dataset holds cannot be deleted (the error names the datasets).
Must not import FastAPI, torch or the learning code.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from backend.store.db import Database, NotFound
from backend.store.demos import DemoRepository, DemoValidationError, _now

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
REFERENCE = re.compile(r"^(?P<name>[^@\s]+)(@(?P<version>\d{1,9}))?$")


@dataclass
class DatasetRecord:
    """One version of a dataset."""

    id: int
    name: str
    version: int
    task: str
    demo_ids: list[int]
    content_hash: str
    selector: str  # what chose the demos when this version was made
    description: str
    owner: str
    created_at: str

    @property
    def reference(self) -> str:
        """`NAME@VERSION`, what a run's demo selector says (`dataset:NAME@VERSION`)."""
        return f"{self.name}@{self.version}"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "reference": self.reference, "demos": len(self.demo_ids)}

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> DatasetRecord:
        values = dict(row)
        values["demo_ids"] = json.loads(values["demo_ids"])
        return cls(**values)


class DatasetRepository:
    """The `datasets` and `dataset_demos` tables."""

    def __init__(self, database: Database, demos: DemoRepository) -> None:
        self.database = database
        self.demos = demos

    def content_hash(self, ids: Sequence[int]) -> str:
        """sha256 over each demo's id, arrays digest and training-relevant metadata, in id
        order (the same demos give the same hash in any database)."""
        records = {r.id: r for r in self.demos.list(ids=list(ids))}
        digests = self.demos.digests(list(ids))
        hasher = hashlib.sha256()
        for demo_id in sorted(ids):
            record = records[demo_id]
            hasher.update(json.dumps([demo_id, digests.get(demo_id), record.task,
                                      record.control_mode, record.success],
                                     sort_keys=True).encode())
        return hasher.hexdigest()

    def create(self, name: str, task: str, selector: str, *, description: str = "",
               owner: str = "") -> DatasetRecord:
        """The next version of `name`: the `task` demos `selector` chooses now."""
        if not isinstance(name, str) or not NAME.match(name):
            raise DemoValidationError(f"bad dataset name {str(name)[:80]!r}: 1-64 letters, "
                                      "digits, _ . - (starting with a letter or digit)")
        if len(description) > 10_000:
            raise DemoValidationError("dataset description must be at most 10000 characters")
        existing = self.list(name=name)
        if existing and existing[0].task != task:  # checked again in the write below
            raise DemoValidationError(f"dataset {name!r} holds {existing[0].task} demos; a new "
                                      f"version cannot hold {task} demos (use another name)")
        ids = self.demos.select(task, selector)
        if not ids:
            raise DemoValidationError(f"selector {selector!r} chooses no {task} demos: a "
                                      "dataset holds at least one")
        digest = self.content_hash(ids)
        with self.database.write() as db:
            row = db.conn.execute("SELECT MAX(version) FROM datasets WHERE name = ?",
                                  [name]).fetchone()
            others = db.conn.execute("SELECT DISTINCT task FROM datasets WHERE name = ?",
                                     [name]).fetchall()
            if others and others[0][0] != task:
                raise DemoValidationError(f"dataset {name!r} holds {others[0][0]} demos; a new "
                                          f"version cannot hold {task} demos (use another name)")
            version = (row[0] or 0) + 1
            cursor = db.conn.execute(
                "INSERT INTO datasets (name, version, task, demo_ids, content_hash, selector, "
                "description, owner, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [name, version, task, json.dumps(ids), digest, selector, description, owner,
                 _now()])
            dataset_id = cursor.lastrowid
            db.conn.executemany("INSERT INTO dataset_demos (dataset_id, demo_id) VALUES (?, ?)",
                                [(dataset_id, i) for i in ids])
        return self.get(name, version)

    def get(self, name: str, version: int | None = None) -> DatasetRecord:
        """A version of `name` (the latest if None); NotFound names what exists."""
        if version is None:
            rows = self.database.rows("SELECT * FROM datasets WHERE name = ? "
                                      "ORDER BY version DESC LIMIT 1", [name])
        else:
            rows = self.database.rows("SELECT * FROM datasets WHERE name = ? AND version = ?",
                                      [name, int(version)])
        if not rows:
            versions = [r["version"] for r in self.database.rows(
                "SELECT version FROM datasets WHERE name = ? ORDER BY version", [name])]
            if versions:
                raise NotFound(f"dataset {name!r} has no version {version}; it has "
                               f"{', '.join(map(str, versions))}")
            raise NotFound(f"dataset {str(name)[:80]!r} does not exist")
        return DatasetRecord.from_row(rows[0])

    def resolve(self, reference: str) -> DatasetRecord:
        """The dataset `NAME@VERSION` or `NAME` (latest) names."""
        match = REFERENCE.match(reference.strip())
        if not match:
            raise DemoValidationError(f"bad dataset reference {reference[:80]!r}; use NAME or "
                                      "NAME@VERSION")
        version = match.group("version")
        return self.get(match.group("name"), None if version is None else int(version))

    def pin(self, selector: str | None) -> str | None:
        """The selector with every `dataset:NAME` part made `dataset:NAME@LATEST` (a run
        cites the version it trained on); other parts unchanged. NotFound for an unknown
        dataset or version."""
        if not selector or "dataset:" not in selector:
            return selector
        parts = []
        for part in selector.split("+"):
            text = part.strip()
            if text.startswith("dataset:"):
                text = f"dataset:{self.resolve(text.split(':', 1)[1]).reference}"
            parts.append(text)
        return "+".join(parts)

    def list(self, *, task: str | None = None, name: str | None = None) -> list[DatasetRecord]:
        clauses, params = [], []
        if task is not None:
            clauses.append("task = ?")
            params.append(task)
        if name is not None:
            clauses.append("name = ?")
            params.append(name)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        return [DatasetRecord.from_row(r) for r in self.database.rows(
            f"SELECT * FROM datasets {where} ORDER BY name, version", params)]

    def holding(self, demo_id: int) -> list[str]:
        """References (`NAME@VERSION`) of the datasets that hold a demo."""
        return [f"{r['name']}@{r['version']}" for r in self.database.rows(
            "SELECT d.name, d.version FROM dataset_demos x JOIN datasets d ON d.id = x.dataset_id "
            "WHERE x.demo_id = ? ORDER BY d.name, d.version", [demo_id])]
