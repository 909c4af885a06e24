"""The run queue: atomic claims, fenced writes, lease expiry and resume, cancellation."""

from __future__ import annotations

import multiprocessing as mp
import time

import pytest

from backend.store import LeaseLost, RunSpec, RunStateError, Store


def spec(seed=0, **kw) -> RunSpec:
    values = dict(algo="dapg", task="door", config={"iterations": 5, "seed": seed}, seed=seed,
                  demo_ids=[1, 2], iterations=5, group_id="g1")
    values.update(kw)
    return RunSpec(**values)


def test_claim_is_fifo_and_exclusive(store):
    a, b = store.runs.create_many([spec(0), spec(1)])
    first = store.runs.claim("w1", 30)
    second = store.runs.claim("w2", 30)
    assert (first.id, second.id) == (a, b)
    assert first.status == "running" and first.worker_id == "w1" and first.attempts == 1
    assert store.runs.claim("w3", 30) is None


def test_a_fixed_reward_run_on_a_checkpoint_starts_once_the_source_has_kept_it(store):
    """Its last reward: after the source finishes. A named checkpoint's: as soon as the
    source has written that reward_model, while it trains on."""
    (source,) = store.runs.create_many([spec(algo="airl")])
    last, at_2 = store.runs.create_many([
        spec(algo="npg", demo_ids=[], reward_of={"run_id": source, "iteration": None}),
        spec(algo="npg", demo_ids=[], reward_of={"run_id": source, "iteration": 2})])
    assert store.runs.claim("w1", 30).id == source
    assert store.runs.claim("w2", 30) is None
    store.runs.put_artifact(source, "w1", "reward_model", 1, b"g-1", {}, 30)
    store.runs.save_checkpoint(source, "w1", 2, b"state-2", 30)  # a checkpoint is not enough
    assert store.runs.claim("w2", 30) is None
    store.runs.put_artifact(source, "w1", "reward_model", 2, b"g-2", {}, 30)
    assert store.runs.claim("w2", 30).id == at_2
    assert store.runs.claim("w3", 30) is None  # the last reward waits for the end
    store.runs.finish(source, "w1", "succeeded")
    assert store.runs.claim("w3", 30).id == last


def test_fenced_writes_and_lease_takeover(store):
    (run_id,) = store.runs.create_many([spec()])
    store.runs.claim("w1", lease_seconds=0.2)
    store.runs.add_metrics(run_id, "w1", 0, {"success_rate": 0.1}, 0.2)
    store.runs.save_checkpoint(run_id, "w1", 0, b"state-0", 0.2)
    store.runs.add_metrics(run_id, "w1", 1, {"success_rate": 0.4}, 0.2)
    store.runs.add_metrics(run_id, "w1", 2, {"success_rate": 0.3}, 0.2)
    time.sleep(0.3)  # w1 "dies": its lease expires
    run = store.runs.claim("w2", 30)
    assert run.id == run_id and run.worker_id == "w2" and run.attempts == 2
    assert run.checkpoint_iteration == 0 and run.iteration == 0
    # Metrics after the checkpoint are gone (they will be recomputed), before it kept.
    assert [m["iteration"] for m in store.runs.metrics(run_id)] == [0]
    with pytest.raises(LeaseLost):
        store.runs.add_metrics(run_id, "w1", 1, {"success_rate": 0.4}, 30)
    with pytest.raises(LeaseLost):
        store.runs.heartbeat(run_id, "w1", 30)
    store.runs.add_metrics(run_id, "w2", 1, {"success_rate": 0.5}, 30)
    record = store.runs.get(run_id)
    assert record.best_success == 0.5 and record.last_success == 0.5 and record.iteration == 1
    assert any("resumes from iteration 0" in line["message"] for line in store.runs.logs(run_id))
    store.runs.finish(run_id, "w2", "succeeded")
    assert store.runs.get(run_id).status == "succeeded"
    with pytest.raises(LeaseLost):
        store.runs.finish(run_id, "w2", "failed")


def test_cancel_queued_and_running(store):
    queued, running = store.runs.create_many([spec(0), spec(1)])
    store.runs.claim("w1", 30)  # takes `queued` (lowest id)
    assert store.runs.request_cancel(running).status == "cancelled"  # still queued → at once
    assert store.runs.heartbeat(queued, "w1", 30) is False
    store.runs.request_cancel(queued)
    assert store.runs.heartbeat(queued, "w1", 30) is True  # the worker sees the request
    assert store.runs.add_metrics(queued, "w1", 0, {"success_rate": 0.0}, 30) is True
    store.runs.finish(queued, "w1", "cancelled")
    assert store.runs.metrics(queued)[0]["iteration"] == 0  # metrics kept
    with pytest.raises(RunStateError, match="already cancelled"):
        store.runs.request_cancel(queued)


def test_release_requeues_and_delete_rules(store):
    (run_id,) = store.runs.create_many([spec()])
    store.runs.claim("w1", 30)
    store.runs.add_metrics(run_id, "w1", 0, {}, 30)
    with pytest.raises(RunStateError, match="running"):
        store.runs.delete(run_id)
    store.runs.release(run_id, "w1")
    record = store.runs.get(run_id)
    assert record.status == "queued" and record.worker_id is None and record.iteration == -1
    assert store.runs.metrics(run_id) == []  # no checkpoint yet: everything is recomputed
    store.runs.delete(run_id)
    assert store.runs.list() == []


def test_poison_run_fails_after_max_attempts(store):
    from backend.store.runs import MAX_ATTEMPTS

    (run_id,) = store.runs.create_many([spec()])
    for attempt in range(MAX_ATTEMPTS):
        assert store.runs.claim(f"w{attempt}", 30, now=1000.0 + attempt * 100).id == run_id
    assert store.runs.claim("w-last", 30, now=1e9) is None
    record = store.runs.get(run_id)
    assert record.status == "failed" and "giving up" in record.error


def _claimer(path: str, name: str, out) -> None:
    s = Store.open(path)
    got = []
    while (run := s.runs.claim(name, 300)) is not None:
        got.append(run.id)
    out.put(got)


@pytest.mark.server
def test_concurrent_claimers_never_share_a_run(tmp_path):
    path = str(tmp_path / "q.sqlite")
    Store.open(path).runs.create_many([spec(i) for i in range(60)])
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_claimer, args=(path, f"w{i}", out)) for i in range(3)]
    for p in procs:
        p.start()
    claimed = [out.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    flat = [i for got in claimed for i in got]
    assert sorted(flat) == list(range(1, 61))  # every run exactly once
