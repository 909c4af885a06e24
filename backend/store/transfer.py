"""Import and export of demonstrations between files (and Minari dataset folders) and the
store, used by the CLI and REST.

Imports parse and validate the whole file first, then write every demo in one transaction:
a bad demo anywhere in a file means nothing from that file is stored.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from backend.sim.constants import CONTROL_MODES
from backend.store import Store, lerobot_format
from backend.store.demos import DemoMeta, DemoValidationError
from backend.store.formats import FormatError, ParsedDemo, read_demos, write_demos
from backend.store.minari_format import (
    dataset_zip,
    default_dataset_id,
    read_dataset,
    write_dataset,
)

# Metadata fields restored from DexStudio NPZ/JSON files and Minari exports (everything else is
# recomputed).
_META_FIELDS = ("demonstrator", "source", "control_mode", "pso_enabled", "pso_settings", "tags",
                "notes", "extra")


def import_demos(store: Store, data: bytes, fmt: str, task: str, *,
                 demonstrator: str | None = None, source: str = "import",
                 tags: Sequence[str] = ()) -> list[int]:
    """Parse `data` (dapg | npz | json) as demos of `task` and store them all-or-nothing.

    Demos without per-step goals get them recomputed from their observations where the task
    allows it (relocate, door, pen), so their success is known.
    """
    spec = _task(task)
    # Our own formats carry each demo's control mode (its MDP: velocity-control demos have
    # the hand's joint velocities in their observations), checked per demo below.
    own = fmt in ("npz", "json")
    parsed = read_demos(data, fmt, task, obs_dim=None if own else spec.obs_dim,
                        act_dim=spec.act_dim)
    return _store_parsed(store, parsed, spec, keep_source=fmt != "dapg",
                         demonstrator=demonstrator, source=source, tags=tags)


def import_minari(store: Store, path_or_id: str | Path, task: str | None = None, *,
                  demonstrator: str | None = None, source: str = "import",
                  tags: Sequence[str] = ()) -> tuple[str, str, list[int]]:
    """Store every episode of a local Minari dataset (ours, or D4RL's Adroit layout)
    all-or-nothing; (task, dataset id, new demo ids). The task defaults to the dataset's env's."""
    if task is not None:
        _task(task)  # an unknown task is named before the dataset is read
    found, dataset_id, parsed = read_dataset(path_or_id, task)
    ids = _store_parsed(store, parsed, _task(found), keep_source=True,
                        demonstrator=demonstrator, source=source, tags=tags)
    return found, dataset_id, ids


def _task(task: str) -> Any:
    from backend.sim.tasks import load, task_names

    if task not in task_names():
        raise DemoValidationError(f"unknown task {task!r}; expected one of {', '.join(task_names())}")
    return load(task)


def _store_parsed(store: Store, parsed: Sequence[ParsedDemo], spec: Any, *, keep_source: bool,
                  demonstrator: str | None, source: str, tags: Sequence[str]) -> list[int]:
    """Validate parsed demos of the task `spec` (initial states, metadata; goals recomputed
    where missing) and store them in one transaction. `keep_source`: a demo's recorded source
    (our own formats) wins over `source`."""
    from backend.sim.tasks import load

    batch = []
    specs = {"position": spec}
    for i, demo in enumerate(parsed):
        traj = demo.trajectory
        control = demo.meta.get("control_mode", "position")
        if not isinstance(control, str) or control not in CONTROL_MODES:
            raise FormatError(f"demo {i}: unknown control_mode {control!r}; expected one of "
                              f"{', '.join(CONTROL_MODES)}")
        if control not in specs:
            specs[control] = load(spec.name, control=control)
        mdp = specs[control]
        if traj.obs_dim != mdp.obs_dim:
            raise FormatError(f"demo {i}: observations have {traj.obs_dim} dims; a {spec.name} "
                              f"demo of {control} control has {mdp.obs_dim}")
        if traj.goal_achieved is None:
            traj = traj.with_arrays(goal_achieved=spec.goals_from_observations(traj.observations))
        if traj.init_state:
            try:
                spec.check_state(traj.init_state)
            except ValueError as exc:
                raise FormatError(f"demo {i}: {exc}") from exc
        values: dict[str, Any] = {k: demo.meta[k] for k in _META_FIELDS if k in demo.meta}
        if not keep_source or "source" not in values:
            values["source"] = source
        if demonstrator is not None:
            values["demonstrator"] = demonstrator
        values.setdefault("demonstrator", "unknown")
        if demo.meta.get("created_at") is not None:
            values["recorded_at"] = demo.meta["created_at"]
        values["tags"] = list(dict.fromkeys([*values.get("tags", []), *tags]))
        meta = DemoMeta(task=spec.name, **values)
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


def export_demos(store: Store, ids: Sequence[int], fmt: str, *,
                 dataset_id: str | None = None, video: bool = True) -> bytes:
    """One file (dapg | npz | json, or minari: the dataset folder zipped, `dataset_id` default
    dexstudio/<task>/demos-v0; or lerobot: the LeRobotDataset folder zipped, with a video of
    the studio camera unless `video` is False) holding the given demos, in the given order."""
    records = _records(store, ids, fmt)
    if fmt == "minari":
        dataset_id = dataset_id or default_dataset_id(records[0].task)
    digests = store.demos.digests([r.id for r in records])
    key = (str(store.path), fmt, dataset_id, video if fmt == "lerobot" else None, tuple(
        (r.id, digests.get(r.id), r.created_at, json.dumps(_meta(r), sort_keys=True))
        for r in records))
    cached = _cache.get(key)
    if cached is not None:
        return cached
    demos = _demos(store, records)
    if fmt == "minari":
        data = dataset_zip(demos, dataset_id)
    elif fmt == "lerobot":
        data = lerobot_format.dataset_zip(
            demos, f"{records[0].task}-demos",
            video=lerobot_format.RenderOptions() if video else None)
    else:
        data = write_demos(demos, fmt)
    _cache.put(key, data)
    return data


def export_minari(store: Store, ids: Sequence[int], root: str | Path,
                  dataset_id: str | None = None) -> tuple[str, Path]:
    """Write the given demos as a Minari dataset under the datasets root `root`:
    (dataset id, its folder)."""
    records = _records(store, ids, "minari")
    dataset_id = dataset_id or default_dataset_id(records[0].task)
    return dataset_id, write_dataset(_demos(store, records), root, dataset_id)


def export_lerobot(store: Store, ids: Sequence[int], folder: str | Path, *,
                   video: lerobot_format.RenderOptions | None = lerobot_format.RenderOptions()
                   ) -> lerobot_format.LeRobotExport:
    """Write the given demos as a LeRobotDataset folder `folder` (which must not exist)."""
    records = _records(store, ids, "lerobot")
    return lerobot_format.write_dataset(_demos(store, records), folder, video=video)


def _records(store: Store, ids: Sequence[int], fmt: str) -> list[Any]:
    if not ids:
        raise DemoValidationError("no demos selected for export")
    records = [store.demos.get(i) for i in ids]
    tasks = sorted({r.task for r in records})
    if len(tasks) > 1 and fmt in ("dapg", "minari", "lerobot"):
        kind = {"dapg": "DAPG file", "minari": "Minari dataset", "lerobot": "LeRobot export"}[fmt]
        raise DemoValidationError(f"a {kind} holds one task; selection spans {tasks}")
    velocity = [r.id for r in records if r.control_mode != "position"]
    if velocity and fmt in ("dapg", "minari"):
        # Both name the gymnasium-robotics v1 MDP (position servos, its observation); a
        # velocity-control demo's 63-d observations and velocity actions are not episodes of it.
        raise DemoValidationError(
            f"demo(s) {velocity} were recorded with velocity control; {fmt} files hold episodes "
            "of the position-control MDP (export them as npz or json)")
    return records


def _demos(store: Store, records: list[Any]) -> list[tuple[Any, dict[str, Any]]]:
    return [(store.demos.load(r.id), _meta(r)) for r in records]


def _meta(record: Any) -> dict[str, Any]:
    # created_at travels with the demo: a re-imported demo keeps when it was recorded.
    return {**{k: getattr(record, k) for k in _META_FIELDS}, "id": record.id,
            "created_at": record.created_at}
