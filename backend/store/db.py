"""SQLite connection handling for several processes: WAL, busy timeout, `BEGIN IMMEDIATE` writes,
and schema migrations.

Measured on the target machine (DESIGN.md): with WAL and a 30 s busy timeout, deferred
transactions still fail with "database is locked" under concurrent writers, because a reader
that later upgrades to a writer cannot wait for the lock. Every write here therefore starts
with `BEGIN IMMEDIATE`, which takes the write lock up front and lets the busy timeout work.

Connections are per thread (FastAPI runs sync routes on a thread pool). sqlite-utils is used
on top of the raw connection for schema work and queries; its own `atomic()` nests as a
savepoint inside our transaction, so it never commits early.
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import sqlite_utils

log = logging.getLogger(__name__)

BUSY_TIMEOUT_S = 30.0
#: SQLite's INTEGER is 64-bit signed: larger Python ints cannot be bound (OverflowError), so
#: ids and offsets from outside are checked against this bound before they reach a query.
SQLITE_INT_MAX = 2**63 - 1


class StoreError(Exception):
    """A database problem a user can act on (locked, read-only, corrupt, missing)."""


class NotFound(StoreError):
    """A requested row does not exist."""


Migration = Callable[[sqlite_utils.Database], None]


class Database:
    """A SQLite database file shared by threads and processes."""

    def __init__(self, path: str | Path, migrations: list[Migration], *,
                 busy_timeout_s: float = BUSY_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.busy_timeout_s = float(busy_timeout_s)
        self._local = threading.local()
        self._migrations = migrations
        if str(self.path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._migrate()

    # ---------------------------------------------------------------- connections
    def _connect(self) -> sqlite_utils.Database:
        try:
            conn = sqlite3.connect(str(self.path), timeout=self.busy_timeout_s,
                                   isolation_level=None, check_same_thread=False)
            conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
            conn.execute("PRAGMA foreign_keys = ON")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal" and str(self.path) != ":memory:":
                log.warning("SQLite journal mode is %s, not WAL, for %s", mode, self.path)
            conn.execute("PRAGMA synchronous = NORMAL")  # safe with WAL: durable at checkpoint
        except sqlite3.OperationalError as exc:
            raise StoreError(f"cannot open database {self.path}: {exc}") from exc
        return sqlite_utils.Database(conn)

    @property
    def db(self) -> sqlite_utils.Database:
        """This thread's connection (opened on first use)."""
        db = getattr(self._local, "db", None)
        if db is None:
            db = self._connect()
            self._local.db = db
        return db

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        """Rows of a read query as dicts. Plain cursor reads: sqlite-utils' `query()` wraps
        every statement in a savepoint, which cost ~15% of the API's CPU under load."""
        cursor = self.db.conn.execute(sql, params)
        names = [d[0] for d in cursor.description or ()]
        return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]

    def close(self) -> None:
        """Close this thread's connection."""
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None

    # ---------------------------------------------------------------- transactions
    @contextlib.contextmanager
    def write(self, retries: int = 3, *, busy_timeout_s: float | None = None
              ) -> Iterator[sqlite_utils.Database]:
        """A write transaction started with BEGIN IMMEDIATE; commits on success, rolls back on
        any exception. Acquiring the lock is retried (it is safe: nothing has been done yet).
        `busy_timeout_s` overrides the connection's wait for this transaction (best-effort
        bookkeeping writes use a short one so that they never stall a request)."""
        db = self.db
        if db.conn.in_transaction:  # nested use: join the outer transaction
            yield db
            return
        wait_s = self.busy_timeout_s if busy_timeout_s is None else busy_timeout_s
        if busy_timeout_s is not None:
            db.conn.execute(f"PRAGMA busy_timeout = {int(wait_s * 1000)}")
        try:
            self._begin_immediate(db, retries, wait_s)
        finally:
            if busy_timeout_s is not None:
                db.conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
        try:
            yield db
        except sqlite3.OperationalError as exc:
            if db.conn.in_transaction:
                db.conn.execute("ROLLBACK")
            # The database's state (read-only file, lock, full disk) is a StoreError the API
            # answers with 503; anything else (a bug in a query) stays what it is.
            if _environmental(exc):
                raise _translate(exc, self.path) from exc
            raise
        except BaseException:
            if db.conn.in_transaction:
                db.conn.execute("ROLLBACK")
            raise
        try:
            db.conn.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            if db.conn.in_transaction:
                db.conn.execute("ROLLBACK")
            raise _translate(exc, self.path) from exc

    def _begin_immediate(self, db: sqlite_utils.Database, retries: int, wait_s: float) -> None:
        for attempt in range(retries + 1):
            try:
                db.conn.execute("BEGIN IMMEDIATE")
                return
            except sqlite3.OperationalError as exc:
                message = str(exc).lower()
                if "readonly" in message or "read-only" in message:
                    raise StoreError(f"database {self.path} is read-only: {exc}") from exc
                if "locked" in message or "busy" in message:
                    if attempt == retries:
                        raise StoreError(
                            f"database {self.path} stayed locked for "
                            f"{wait_s * (retries + 1):.0f} s; another process holds "
                            "a long write transaction") from exc
                    time.sleep(0.05 * (attempt + 1))
                    continue
                raise StoreError(f"cannot start a write on {self.path}: {exc}") from exc

    # ---------------------------------------------------------------- migrations
    def _migrate(self) -> None:
        db = self.db
        try:
            # Only an out-of-date schema needs a write: an up-to-date database opens even when
            # its file is read-only (reads work; writes then fail with a clear StoreError).
            if db.conn.execute("PRAGMA user_version").fetchone()[0] >= len(self._migrations):
                return
            with self.write():
                version = db.conn.execute("PRAGMA user_version").fetchone()[0]
                for number, migration in enumerate(self._migrations[version:], start=version + 1):
                    log.info("migrating %s to schema version %d", self.path, number)
                    migration(db)
                    db.conn.execute(f"PRAGMA user_version = {number}")
        except sqlite3.DatabaseError as exc:
            raise _translate(exc, self.path) from exc

    @property
    def schema_version(self) -> int:
        return int(self.db.conn.execute("PRAGMA user_version").fetchone()[0])

    def integrity_check(self) -> str:
        """`PRAGMA integrity_check` result ("ok" when healthy)."""
        return str(self.db.conn.execute("PRAGMA integrity_check").fetchone()[0])

    def backup(self, destination: str | Path) -> None:
        """Online backup to a new file (consistent even while other processes write)."""
        target = sqlite3.connect(str(destination))
        try:
            self.db.conn.backup(target)
        finally:
            target.close()


_ENVIRONMENTAL = ("readonly", "read-only", "locked", "busy", "disk is full", "disk i/o error",
                  "malformed", "not a database")


def _environmental(exc: sqlite3.DatabaseError) -> bool:
    message = str(exc).lower()
    return any(part in message for part in _ENVIRONMENTAL)


def _translate(exc: sqlite3.DatabaseError, path: Path) -> StoreError:
    message = str(exc).lower()
    if "readonly" in message or "read-only" in message:
        return StoreError(f"database {path} is read-only: {exc}")
    if "locked" in message or "busy" in message:
        return StoreError(f"database {path} is locked by another process: {exc}")
    if "disk is full" in message or "disk i/o error" in message:
        return StoreError(f"cannot write database {path}: {exc}")
    if "malformed" in message or "not a database" in message:
        return StoreError(f"database {path} is corrupt or not a DexStudio database: {exc}")
    return StoreError(f"database error on {path}: {exc}")
