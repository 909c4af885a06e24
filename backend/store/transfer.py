"""Import and export of demonstrations between files and the store (used by the CLI and REST).

Imports parse and validate the whole file first, then write every demo in one transaction:
a bad demo anywhere in a file means nothing from that file is stored.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

from backend.store import Store
from backend.store.demos import DemoMeta, DemoValidationError
from backend.store.formats import FormatError, read_demos, write_demos

# Metadata fields restored from DexStudio NPZ/JSON files (everything else is recomputed).
_META_FIELDS = ("demonstrator", "source", "control_mode", "pso_enabled", "pso_settings", "tags",
                "notes", "extra")


def import_demos(store: Store, data: bytes, fmt: str, task: str, *,
                 demonstrator: str | None = None, source: str = "import",
                 tags: Sequence[str] = ()) -> list[int]:
    """Parse `data` (dapg | npz | json) as demos of `task` and store them all-or-nothing.

    Demos without per-step goals get them recomputed from their observations where the task
    allows it (relocate, door, pen), so their success is known.
    """
    from backend.sim.tasks import load, task_names

    if task not in task_names():
        raise DemoValidationError(f"unknown task {task!r}; expected one of {', '.join(task_names())}")
    spec = load(task)
    parsed = read_demos(data, fmt, task, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
    batch = []
    for i, demo in enumerate(parsed):
        traj = demo.trajectory
        if traj.goal_achieved is None:
            traj.goal_achieved = spec.goals_from_observations(traj.observations)
        if traj.init_state:
            try:
                spec.check_state(traj.init_state)
            except ValueError as exc:
                raise FormatError(f"demo {i}: {exc}") from exc
        values: dict[str, Any] = {k: demo.meta[k] for k in _META_FIELDS if k in demo.meta}
        if fmt == "dapg" or "source" not in values:
            values["source"] = source
        if demonstrator is not None:
            values["demonstrator"] = demonstrator
        values.setdefault("demonstrator", "unknown")
        values["tags"] = list(dict.fromkeys([*values.get("tags", []), *tags]))
        meta = DemoMeta(task=task, **values)
        try:
            meta.validate()
        except DemoValidationError as exc:
            raise FormatError(f"demo {i}: {exc}") from exc
        batch.append((traj, meta))
    return store.demos.add_many(batch)


class _ExportCache:
    """Recently exported files, keyed by what they contain. A demo's arrays never change
    after it is saved, so a key of (database, format, every demo's id + sha256 + metadata)
    cannot serve stale content; deleting or editing a demo changes the key. Compressing
    NPZ/JSON costs 6–13 ms a demo, which dominated the API's CPU under download load."""

    def __init__(self, max_bytes: int = 64 * 1024 * 1024) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple, bytes] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()

    def get(self, key: tuple) -> bytes | None:
        with self._lock:
            data = self._items.get(key)
            if data is not None:
                self._items.move_to_end(key)
            return data

    def put(self, key: tuple, data: bytes) -> None:
        if len(data) > self.max_bytes // 4:
            return
        with self._lock:
            if key in self._items:
                return
            self._items[key] = data
            self._size += len(data)
            while self._size > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self._size -= len(old)


_cache = _ExportCache()


def export_demos(store: Store, ids: Sequence[int], fmt: str) -> bytes:
    """One file (dapg | npz | json) holding the given demos, in the given order."""
    if not ids:
        raise DemoValidationError("no demos selected for export")
    records = [store.demos.get(i) for i in ids]
    digests = store.demos.digests([r.id for r in records])
    key = (str(store.path), fmt, tuple(
        (r.id, digests.get(r.id), r.created_at, json.dumps(_meta(r), sort_keys=True))
        for r in records))
    cached = _cache.get(key)
    if cached is not None:
        return cached
    data = _export(store, records, fmt)
    _cache.put(key, data)
    return data


def _export(store: Store, records: list[Any], fmt: str) -> bytes:
    tasks = {r.task for r in records}
    if len(tasks) > 1 and fmt == "dapg":
        raise DemoValidationError(f"a DAPG file holds one task; selection spans {sorted(tasks)}")
    return write_demos([(store.demos.load(r.id), _meta(r)) for r in records], fmt)


def _meta(record: Any) -> dict[str, Any]:
    return {**{k: getattr(record, k) for k in _META_FIELDS}, "id": record.id}
