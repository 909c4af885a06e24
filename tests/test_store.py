"""Demo store: atomic saves, filters, formats round-trip, restricted unpickling, concurrency."""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import sqlite3

import numpy as np
import pytest

from backend.core.trajectory import Trajectory, TrajectoryError
from backend.store import DemoMeta, NotFound, Store
from backend.store.demos import DemoValidationError
from backend.store.formats import FormatError, UnsafePickleError, read_demos, write_demos
from backend.store.transfer import export_demos, import_demos


def make_traj(task="relocate", length=12, seed=0, obs_dim=39, act_dim=30) -> Trajectory:
    rng = np.random.default_rng(seed)
    return Trajectory(task=task, observations=rng.normal(size=(length, obs_dim)),
                      actions=rng.uniform(-1, 1, (length, act_dim)), rewards=rng.normal(size=length),
                      goal_achieved=rng.random(length) > 0.5, qpos=rng.normal(size=(length, 36)),
                      qvel=rng.normal(size=(length, 36)), keypoints=rng.normal(size=(length, 21, 3)),
                      pso_active=rng.random(length) > 0.7,
                      init_state={"qpos": np.zeros(36), "qvel": np.zeros(36),
                                  "obj_pos": np.array([0.1, 0.0, 0.035]),
                                  "target_pos": np.array([0.0, 0.1, 0.2])},
                      final_observation=rng.normal(size=obs_dim))


def test_add_load_roundtrip_and_metadata(store):
    traj = make_traj()
    demo_id = store.demos.add(traj, DemoMeta(task="relocate", demonstrator="ana", source="studio",
                                             pso_enabled=True, pso_settings={"particles": 16},
                                             tags=["first"]))
    record = store.demos.get(demo_id)
    assert (record.task, record.demonstrator, record.source, record.length) == ("relocate", "ana", "studio", 12)
    assert record.pso_enabled and record.pso_settings == {"particles": 16}
    assert record.success_steps == int(traj.goal_achieved.sum())
    assert record.success == (traj.goal_achieved.sum() > 25)
    assert record.pso_steps == int(traj.pso_active.sum()) and record.has_keypoints
    back = store.demos.load(demo_id)
    for name, value in traj.arrays().items():
        np.testing.assert_array_equal(back.arrays()[name], value)


def test_filters_selectors_update_delete(store):
    ids = store.demos.add_many([
        (make_traj(seed=i), DemoMeta(task="relocate", demonstrator=f"d{i % 2}", source="synthetic",
                                     success=i % 3 == 0, tags=["a"] if i < 2 else []))
        for i in range(6)])
    assert store.demos.count(task="relocate") == 6
    assert [r.id for r in store.demos.list(demonstrator="d1")] == ids[1::2]
    assert store.demos.select("relocate", "success") == [ids[0], ids[3]]
    assert store.demos.select("relocate", "tag:a") == ids[:2]
    assert store.demos.select("relocate", "tag:a+success") == [ids[0]]
    assert store.demos.select("relocate", f"ids:{ids[4]},{ids[5]}") == ids[4:]
    with pytest.raises(DemoValidationError, match="do not exist"):
        store.demos.select("relocate", "ids:999")
    with pytest.raises(DemoValidationError, match="bad demo selector"):
        store.demos.select("relocate", "colour:red")
    assert [r.id for r in store.demos.list(order_by="id", descending=True, limit=2)] == ids[::-1][:2]
    with pytest.raises(DemoValidationError, match="order by"):
        store.demos.list(order_by="id; DROP TABLE demos")
    record = store.demos.update(ids[0], tags=["x", "y"], notes="good grasp")
    assert record.tags == ["x", "y"] and record.notes == "good grasp"
    with pytest.raises(DemoValidationError, match="bad tag"):
        store.demos.update(ids[0], tags=["a,b"])
    store.demos.delete(ids[0])
    with pytest.raises(NotFound):
        store.demos.get(ids[0])
    assert store.database.db.execute("SELECT COUNT(*) FROM demo_data WHERE demo_id = ?",
                                     [ids[0]]).fetchone()[0] == 0


def test_add_many_is_all_or_nothing(store):
    good = (make_traj(), DemoMeta(task="relocate"))
    bad = (make_traj(), DemoMeta(task="relocate", source="martian"))
    with pytest.raises(DemoValidationError, match="martian"):
        store.demos.add_many([good, bad])
    assert store.demos.count() == 0


def test_trajectory_validation_names_the_bad_array():
    with pytest.raises(TrajectoryError, match="actions has 3 rows"):
        Trajectory(task="relocate", observations=np.zeros((4, 39)), actions=np.zeros((3, 30)),
                   rewards=np.zeros(4))
    with pytest.raises(TrajectoryError, match="observations contains NaN"):
        Trajectory(task="relocate", observations=np.full((2, 39), np.nan), actions=np.zeros((2, 30)),
                   rewards=np.zeros(2))


@pytest.mark.parametrize("fmt", ["npz", "json", "dapg"])
def test_export_import_formats_roundtrip(store, fmt):
    ids = store.demos.add_many([(make_traj(seed=i), DemoMeta(task="relocate", demonstrator="bo",
                                                             source="studio", tags=["t"]))
                                for i in range(3)])
    data = export_demos(store, ids, fmt)
    new_ids = import_demos(store, data, fmt, "relocate")
    assert len(new_ids) == 3
    for old, new in zip(ids, new_ids, strict=True):
        a, b = store.demos.load(old), store.demos.load(new)
        keys = ("observations", "actions", "rewards") if fmt == "dapg" else tuple(a.arrays())
        for key in keys:
            np.testing.assert_array_equal(a.arrays()[key], b.arrays()[key])
        if fmt != "dapg":  # our formats keep the metadata too
            assert store.demos.get(new).demonstrator == "bo"
            assert store.demos.get(new).source == "studio"


def test_real_door_demos_import_roundtrip(store, door_demos_path):
    data = door_demos_path.read_bytes()
    ids = import_demos(store, data, "dapg", "door", demonstrator="dapg-human")
    assert len(ids) == 25
    records = store.demos.list(task="door")
    assert sorted(r.length for r in records)[0] == 223 and max(r.length for r in records) == 300
    assert sum(bool(r.success) for r in records) == 6  # recorded hinge angle ≥ 1.35 on > 25 steps
    exported = export_demos(store, ids, "dapg")
    again = import_demos(store, exported, "dapg", "door")
    original = pickle.loads(data)  # trusted shared data: compare against the raw file
    for path, new_id in zip(original, again, strict=True):
        traj = store.demos.load(new_id)
        np.testing.assert_array_equal(traj.observations, path["observations"])
        np.testing.assert_array_equal(traj.actions, path["actions"])
        np.testing.assert_array_equal(traj.rewards, path["rewards"])
        for key, value in path["init_state_dict"].items():
            np.testing.assert_array_equal(traj.init_state[key], value)


class _Exploit:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_runs_nothing(store, tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps([{"observations": np.zeros((2, 39)), "actions": np.zeros((2, 30)),
                             "rewards": np.zeros(2), "init_state_dict": _Exploit(str(marker))}])
    with pytest.raises(UnsafePickleError, match=r"(posix|os)\.system"):
        import_demos(store, payload, "dapg", "relocate")
    assert not marker.exists()
    assert store.demos.count() == 0


def test_bad_files_store_nothing(store):
    good = write_demos([(make_traj(), {})], "dapg")
    with pytest.raises(FormatError, match="actions have 30 dims, the task has 28"):
        import_demos(store, good, "dapg", "door")
    with pytest.raises(FormatError, match="not a readable pickle"):
        import_demos(store, good[:40], "dapg", "relocate")
    with pytest.raises(FormatError, match="not valid JSON"):
        read_demos(b"{nope", "json", "relocate")
    assert store.demos.count() == 0


def _writer(path: str, worker: int, n: int) -> None:
    s = Store.open(path)
    for i in range(n):
        s.demos.add(make_traj(length=5, seed=worker * 1000 + i), DemoMeta(task="relocate",
                                                                          demonstrator=f"w{worker}"))


@pytest.mark.server
def test_concurrent_writer_processes_lose_nothing(tmp_path):
    path = str(tmp_path / "c.sqlite")
    Store.open(path).close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(path, w, 40)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    s = Store.open(path)
    assert s.demos.count() == 120
    assert s.database.integrity_check() == "ok"
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_export_cache_never_serves_stale_files(store):
    (first,) = store.demos.add_many([(make_traj(seed=1), DemoMeta(task="relocate", tags=["a"]))])
    before = export_demos(store, [first], "json")
    assert export_demos(store, [first], "json") == before  # cached, same bytes
    store.demos.update(first, tags=["b"])
    assert b'"b"' in export_demos(store, [first], "json")
    store.demos.delete(first)
    # SQLite may hand the freed id to the next demo: different arrays must not hit the cache.
    (second,) = store.demos.add_many([(make_traj(seed=2), DemoMeta(task="relocate", tags=["b"]))])
    again = read_demos(export_demos(store, [second], "npz"), "npz", "relocate")[0].trajectory
    np.testing.assert_array_equal(again.observations, store.demos.load(second).observations)


def test_a_trajectory_cannot_be_changed_after_validation():
    from dataclasses import FrozenInstanceError

    from backend.core.trajectory import Trajectory, TrajectoryError

    traj = Trajectory(task="relocate", observations=np.zeros((3, 2)), actions=np.zeros((3, 1)),
                      rewards=np.zeros(3), init_state={"qpos": np.zeros(4)})
    with pytest.raises(ValueError, match="read-only"):
        traj.actions[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        traj.init_state["qpos"][0] = 1.0
    with pytest.raises(FrozenInstanceError):
        traj.actions = np.ones((3, 1))
    changed = traj.with_arrays(rewards=np.ones(3))
    assert changed.score == 3.0 and traj.score == 0.0
    with pytest.raises(TrajectoryError, match="rewards has 2 rows"):
        traj.with_arrays(rewards=np.ones(2))
