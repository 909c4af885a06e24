"""API under load: concurrent clients listing and downloading demos while two runs write metrics.

A real `dexstudio serve` (no local workers) on a temporary database with the 25 public DAPG
door demos. Two writer processes each own a running run and record it exactly as a worker
does, through the store's fenced calls: `add_metrics` every 1/`--metric-hz` s (one BEGIN
IMMEDIATE transaction each), a `heartbeat`, and a `save_checkpoint` (100 kB) every 10
iterations. Meanwhile `--clients` concurrent clients (asyncio + httpx, one connection each,
`--think-ms` pause between requests) loop over: list demos (a random page), a demo's metadata,
download a demo (NPZ or DAPG pickle), the runs' metrics. Every non-2xx answer, timeout and
connection error counts as an error; writer errors (e.g. "database is locked") are reported
too.

Last line JSON: {"rps", "p50_ms", "p99_ms", "errors", "requests", "clients", "metric_rows",
"writer_errors", ...}. Target: 0 errors, p99 < 250 ms.

    python benchmarks/load.py [--clients 50] [--seconds 20] [--think-ms 0] [--metric-hz 20]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import multiprocessing as mp
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.store import RunSpec, Store  # noqa: E402
from backend.store.transfer import import_demos  # noqa: E402
from tests.helpers.server import Server  # noqa: E402

DOOR = REPO.parent / "shared" / "data" / "dapg" / "door-v0_demos.pickle"
LEASE_S = 30.0


def writer(db: str, worker_id: str, seconds: float, metric_hz: float, out) -> None:
    """A worker's store traffic for one run: claim, then metrics/heartbeats/checkpoints."""
    store = Store.open(db)
    run = store.runs.claim(worker_id, LEASE_S)
    rows, errors, iteration = 0, 0, 0
    checkpoint = bytes(100_000)
    period = 1.0 / metric_hz
    deadline = time.perf_counter() + seconds
    next_at = time.perf_counter()
    while time.perf_counter() < deadline:
        iteration += 1
        data = {"success_rate": random.random(), "return_mean": random.gauss(100, 10),
                "disc_loss": random.random(), "samples": iteration * 200 * 200,
                "wall_time_s": iteration * period}
        try:
            store.runs.add_metrics(run.id, worker_id, iteration, data, LEASE_S)
            rows += 1
            store.runs.heartbeat(run.id, worker_id, LEASE_S)
            if iteration % 10 == 0:
                store.runs.save_checkpoint(run.id, worker_id, iteration, checkpoint, LEASE_S)
        except Exception as exc:  # counted and reported in the JSON line
            errors += 1
            print(f"writer {worker_id}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        next_at += period
        time.sleep(max(0.0, next_at - time.perf_counter()))
    out.put((rows, errors))


async def client_loop(url: str, token: str, demo_ids: list[int], run_ids: list[int],
                      stop_at: float, think_s: float, latencies: list[tuple[str, float]],
                      errors: list[str], seed: int) -> None:
    import httpx

    rng = random.Random(seed)
    async with httpx.AsyncClient(base_url=url, timeout=10, headers={
            "Authorization": f"Bearer {token}"}) as client:
        while time.perf_counter() < stop_at:
            choice = rng.random()
            if choice < 0.35:
                kind, path = "list", "/api/demos"
                params: dict = {"limit": 25, "offset": rng.randrange(0, 25)}
            elif choice < 0.5:
                kind, path, params = "metadata", f"/api/demos/{rng.choice(demo_ids)}", {}
            elif choice < 0.9:
                path = f"/api/demos/{rng.choice(demo_ids)}/download"
                params = {"format": rng.choice(("npz", "dapg"))}
                kind = f"download_{params['format']}"
            else:
                kind, path = "metrics", f"/api/runs/{rng.choice(run_ids)}/metrics"
                params = {"after": -1}
            start = time.perf_counter()
            try:
                response = await client.get(path, params=params)
                await response.aread()
                if response.status_code != 200:
                    errors.append(f"{path}: {response.status_code}")
            except httpx.HTTPError as exc:
                errors.append(f"{path}: {type(exc).__name__}")
            latencies.append((kind, time.perf_counter() - start))
            if think_s:
                await asyncio.sleep(think_s * rng.uniform(0.5, 1.5))


async def run_clients(url: str, token: str, demo_ids: list[int], run_ids: list[int],
                      clients: int, seconds: float, think_s: float
                      ) -> tuple[list[tuple[str, float]], list[str], float]:
    latencies: list[tuple[str, float]] = []
    errors: list[str] = []
    start = time.perf_counter()
    stop_at = start + seconds
    await asyncio.gather(*(client_loop(url, token, demo_ids, run_ids, stop_at, think_s,
                                       latencies, errors, seed)
                           for seed in range(clients)))
    return latencies, errors, time.perf_counter() - start


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--think-ms", type=float, default=0.0,
                        help="pause between a client's requests (0: back to back)")
    parser.add_argument("--metric-hz", type=float, default=20.0,
                        help="metric rows per second per writing run")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "load.sqlite"
        store = Store.open(db)
        demo_ids = import_demos(store, DOOR.read_bytes(), "dapg", "door")
        token = store.tokens.create("load", "researcher")[0]
        run_ids = store.runs.create_many([
            RunSpec(algo="dapg", task="door", config={}, seed=s, demo_ids=demo_ids,
                    iterations=10**6, group_id="load") for s in range(2)])
        store.close()
        server = Server(db, workers=0).wait_ready()
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        writers = [ctx.Process(target=writer, args=(str(db), f"load-writer-{i}",
                                                    args.seconds + 4, args.metric_hz, out))
                   for i in range(2)]
        try:
            for process in writers:
                process.start()
            time.sleep(2.0)  # writers claimed their runs and are writing
            # The clients' own heap, frozen: a full collection here would stall all 50 clients
            # at once and count as server latency.
            gc.collect()
            gc.freeze()
            latencies, errors, elapsed = asyncio.run(run_clients(
                server.url, token, demo_ids, run_ids, args.clients, args.seconds,
                args.think_ms / 1000))
            results = [out.get(timeout=120) for _ in writers]
        finally:
            for process in writers:
                process.join(timeout=60)
                if process.is_alive():
                    process.kill()
            server.stop()
    metric_rows = sum(r[0] for r in results)
    by_kind: dict[str, list[float]] = {}
    for kind, seconds in latencies:
        by_kind.setdefault(kind, []).append(seconds)
    all_latencies = [seconds for _, seconds in latencies]
    writer_errors = sum(r[1] for r in results)
    result = {
        "rps": round(len(latencies) / elapsed, 1),
        "p50_ms": round(1000 * statistics.median(all_latencies), 1),
        "p99_ms": round(1000 * percentile(all_latencies, 0.99), 1),
        "errors": len(errors),
        "requests": len(latencies),
        "clients": args.clients,
        "think_ms": args.think_ms,
        "seconds": round(elapsed, 1),
        "metric_rows": metric_rows,
        "metric_rows_per_s": round(metric_rows / (args.seconds + 4), 1),
        "writer_errors": writer_errors,
        "p99_ms_by_request": {kind: round(1000 * percentile(values, 0.99), 1)
                              for kind, values in sorted(by_kind.items())},
    }
    if errors:
        print(f"errors (first 10): {errors[:10]}", flush=True)
    print(f"{result['requests']} requests from {args.clients} clients in {elapsed:.1f} s: "
          f"{result['rps']} req/s, p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, "
          f"{result['errors']} errors; writers: {metric_rows} metric rows, "
          f"{writer_errors} errors", flush=True)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
