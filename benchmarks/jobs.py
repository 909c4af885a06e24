"""Job system speed: queue → first-metric latency, and metric-write throughput under read load.

1. first_metric_latency_s: a real server with one local worker; launch a tiny BC run through
   the REST API and time until its first metric row is visible through the API (includes the
   worker's poll, process-level imports already warm, demo loading, one BC epoch and a
   one-episode evaluation). Median over `--launches`.
2. metric_writes_per_s: two writer processes record metric rows for their own running run
   with the same fenced `add_metrics` a worker uses (one BEGIN IMMEDIATE transaction each),
   as fast as they can, while `--readers` concurrent clients follow one run as the dashboard
   does (`GET /api/runs/{id}`, then `GET /api/runs/{id}/metrics?after=<last seen>`).

Last line JSON: {"first_metric_latency_s", "metric_writes_per_s", "read_requests_per_s",
"read_p99_ms", "write_errors"}.

    python benchmarks/jobs.py [--launches 3] [--seconds 10] [--readers 8]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.store import RunSpec, Store  # noqa: E402
from tests.helpers.server import Server, dexstudio, wait_for  # noqa: E402

DOOR = REPO.parent / "shared" / "data" / "dapg" / "door-v0_demos.pickle"


def first_metric_latency(db: Path, launches: int) -> list[float]:
    server = Server(db, workers=1).wait_ready()
    latencies = []
    try:
        with server.client() as client:
            for i in range(launches):
                start = time.perf_counter()
                response = client.post("/api/runs", json={
                    "preset": "BC", "task": "door", "seeds": [i],
                    "config": {"epochs": 2, "eval_episodes": 1}, "task_overrides": {"horizon": 50}})
                run_id = response.json()["runs"][0]["id"]
                wait_for(lambda rid=run_id: client.get(f"/api/runs/{rid}/metrics").json()["metrics"],
                         timeout=120, interval=0.02, what="first metric")
                latencies.append(time.perf_counter() - start)
                wait_for(lambda rid=run_id: client.get(f"/api/runs/{rid}").json()["status"]
                         == "succeeded", timeout=120, what="run end")
    finally:
        server.stop()
    return latencies


def _writer(db: str, run_id: int, seconds: float, out) -> None:
    store = Store.open(db)
    worker = f"bench-writer-{run_id}"
    store.runs.claim(worker, 3600)
    count, errors, iteration = 0, 0, 0
    deadline = time.perf_counter() + seconds
    row = {f"metric_{k}": float(k) for k in range(24)}
    while time.perf_counter() < deadline:
        iteration += 1
        try:
            store.runs.add_metrics(run_id, worker, iteration, {**row, "success_rate": 0.5}, 3600)
            count += 1
        except Exception:  # counted and reported in the JSON line
            errors += 1
    out.put((count, errors))


def write_throughput(db: Path, seconds: float, readers: int) -> dict[str, float]:
    store = Store.open(db)
    ids = store.runs.create_many([RunSpec(algo="bc", task="door", config={}, seed=s, demo_ids=[1],
                                          iterations=10**9, group_id="bench") for s in range(2)])
    server = Server(db, workers=0).wait_ready()
    stop = threading.Event()
    latencies: list[float] = []
    read_errors = [0]

    def reader() -> None:
        # As the dashboard does: the run's record, then only the metric rows not seen yet.
        last = -1
        with server.client() as client:
            while not stop.is_set():
                start = time.perf_counter()
                record = client.get(f"/api/runs/{ids[0]}")
                response = client.get(f"/api/runs/{ids[0]}/metrics", params={"after": last})
                latencies.append(time.perf_counter() - start)
                if response.status_code != 200 or record.status_code != 200:
                    read_errors[0] += 1
                    continue
                rows = response.json()["metrics"]
                if rows:
                    last = rows[-1]["iteration"]

    threads = [threading.Thread(target=reader, daemon=True) for _ in range(readers)]
    for t in threads:
        t.start()
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    # Each writer claims one queued run (claim order = id order), so run i belongs to writer i.
    procs = []
    for run_id in ids:
        p = ctx.Process(target=_writer, args=(str(db), run_id, seconds, out))
        p.start()
        procs.append(p)
        time.sleep(0.5)
    results = [out.get(timeout=seconds + 60) for _ in procs]
    for p in procs:
        p.join()
    stop.set()
    for t in threads:
        t.join(timeout=10)
    server.stop()
    writes = sum(r[0] for r in results)
    latencies.sort()
    return {"metric_writes_per_s": writes / seconds, "write_errors": sum(r[1] for r in results),
            "read_requests_per_s": len(latencies) / seconds,
            "read_p99_ms": 1000 * latencies[int(0.99 * (len(latencies) - 1))] if latencies else None,
            "read_errors": read_errors[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--launches", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--readers", type=int, default=8)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "jobs.sqlite"
        dexstudio("demos", "import", str(DOOR), "--task", "door", db=db)
        latencies = first_metric_latency(db, args.launches)
        print(f"queue → first metric: {', '.join(f'{x:.2f}' for x in latencies)} s", flush=True)
        throughput = write_throughput(Path(tmp) / "writes.sqlite", args.seconds, args.readers)
        print(f"metric writes: {throughput['metric_writes_per_s']:.0f}/s with "
              f"{throughput['read_requests_per_s']:.0f} reads/s (p99 {throughput['read_p99_ms']:.1f} ms)",
              flush=True)
    print(json.dumps({"first_metric_latency_s": round(statistics.median(latencies), 3),
                      **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in throughput.items()}}))


if __name__ == "__main__":
    main()
