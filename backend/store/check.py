"""Consistency check of a store: SQLite's own integrity check plus the demo invariants that a
crash must never break (every demo row has its arrays, their checksum matches, and their
length is the row's length).

Used by `dexstudio db check` and by the crash tests and benchmarks. Read-only; must not import
FastAPI.
"""

from __future__ import annotations

import hashlib
import zipfile
from dataclasses import asdict, dataclass, field
from typing import Any

from backend.store.formats import FormatError, decode_arrays


@dataclass
class CheckReport:
    """What `check_store` found; `ok` when nothing is wrong."""

    integrity: str
    demos: int
    demos_without_arrays: list[int] = field(default_factory=list)
    orphan_arrays: list[int] = field(default_factory=list)
    bad_checksums: list[int] = field(default_factory=list)
    length_mismatches: list[int] = field(default_factory=list)
    unreadable_arrays: list[int] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.integrity == "ok" and not (
            self.demos_without_arrays or self.orphan_arrays or self.bad_checksums
            or self.length_mismatches or self.unreadable_arrays)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def check_store(store: Any, *, decode: bool = True) -> CheckReport:
    """Check `store` (a `backend.store.Store`). `decode=False` skips decoding the arrays (the
    length check), which is the slow part on a large database."""
    database = store.database
    conn = database.db.conn
    report = CheckReport(integrity=database.integrity_check(),
                         demos=int(conn.execute("SELECT COUNT(*) FROM demos").fetchone()[0]))
    report.demos_without_arrays = [r[0] for r in conn.execute(
        "SELECT id FROM demos WHERE id NOT IN (SELECT demo_id FROM demo_data) ORDER BY id")]
    report.orphan_arrays = [r[0] for r in conn.execute(
        "SELECT demo_id FROM demo_data WHERE demo_id NOT IN (SELECT id FROM demos) "
        "ORDER BY demo_id")]
    rows = conn.execute("SELECT d.id, d.task, d.length, a.arrays, a.sha256 FROM demos d "
                        "JOIN demo_data a ON a.demo_id = d.id ORDER BY d.id")
    for demo_id, task, length, blob, digest in rows:
        if hashlib.sha256(blob).hexdigest() != digest:
            report.bad_checksums.append(demo_id)
            continue
        if not decode:
            continue
        try:
            trajectory = decode_arrays(blob, task)
        except (FormatError, ValueError, OSError, KeyError, zipfile.BadZipFile):
            report.unreadable_arrays.append(demo_id)  # the report names it: not silent
            continue
        if trajectory.length != length:
            report.length_mismatches.append(demo_id)
    return report
