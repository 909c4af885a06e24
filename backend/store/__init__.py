"""The SQLite store: demonstrations, datasets, demonstrators, runs, experiments and tokens behind one `Store` object.

`Store.open(path)` creates or migrates the database. Repositories share the per-thread
connections of one `Database`; every write is a BEGIN IMMEDIATE transaction (see db.py).
This package must not import FastAPI, torch or the learning code.
"""

from __future__ import annotations

from pathlib import Path

from backend.store.datasets import DatasetRecord, DatasetRepository
from backend.store.db import BUSY_TIMEOUT_S, Database, NotFound, StoreError
from backend.store.demos import (
    DemoInUse,
    DemoMeta,
    DemonstratorRepository,
    DemoRecord,
    DemoRepository,
    DemoValidationError,
)
from backend.store.experiments import ExperimentRecord, ExperimentRepository, PlannedRun
from backend.store.runs import LeaseLost, RunRecord, RunRepository, RunSpec, RunStateError
from backend.store.schema import MIGRATIONS
from backend.store.tokens import TokenRepository

__all__ = ["DatasetRecord", "DemoInUse", "DemoMeta", "DemoRecord", "DemoValidationError",
           "ExperimentRecord", "LeaseLost",
           "NotFound", "PlannedRun", "RunRecord", "RunSpec", "RunStateError", "Store",
           "StoreError"]


class Store:
    """All repositories over one database file."""

    def __init__(self, database: Database) -> None:
        self.database = database
        self.demos = DemoRepository(database)
        self.demonstrators = DemonstratorRepository(database)
        self.runs = RunRepository(database)
        self.tokens = TokenRepository(database)
        self.experiments = ExperimentRepository(database)
        self.datasets = DatasetRepository(database, self.demos)
        self.demos.datasets = self.datasets  # `dataset:NAME@VERSION` selectors

    @classmethod
    def open(cls, path: str | Path, *, busy_timeout_s: float = BUSY_TIMEOUT_S) -> Store:
        """The store of the database file at `path` (created or migrated); `busy_timeout_s`:
        how long a write waits for another process's write lock."""
        return cls(Database(path, MIGRATIONS, busy_timeout_s=busy_timeout_s))

    @property
    def path(self) -> Path:
        return self.database.path

    def close(self) -> None:
        self.database.close()
