"""Run an experiment file to the end and print its report table: the thesis's comparisons
(experiments/*.json) measured over several seeds.

    python benchmarks/experiments.py experiments/fig-5.6-masking.json --db demos_db/exp.sqlite
    python benchmarks/experiments.py experiments/table-5.1-fixed-reward.json --workers 2

The experiment is queued into the database (`--db`, default `DEXSTUDIO_DB` or
demos_db/dexstudio.sqlite) unless one of the same name and content is there already — then
its runs are reused, so a benchmark that was stopped (or whose machine rebooted) continues
where its runs' checkpoints are. Local workers (`dexstudio worker`, `--workers` processes)
execute the runs; progress lines go to stdout every `--every` seconds, and the last line is
the report table as JSON: {"experiment_id", "name", "complete", "table": [one row per
variant and task]} (columns: README "Experiments"); stopped early (`--timeout`, or the
workers exited) it is the table so far with "complete": false, and the exit status is 1.
The database needs the demos the file selects, e.g. `dexstudio demos generate --task
relocate --policy relocate-expert.pt --episodes 25`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pydantic import ValidationError  # noqa: E402

from backend.api.routes.experiments import launch_experiment  # noqa: E402
from backend.commands import CommandError  # noqa: E402
from backend.commands.experiments import (  # noqa: E402
    api_call,
    parse_experiment,
    read_experiment_file,
)
from backend.core.config import Settings  # noqa: E402
from backend.store import Store  # noqa: E402
from backend.store.reports import experiment_report  # noqa: E402
from backend.store.runs import TERMINAL  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="experiment file (JSON, or YAML with PyYAML)")
    p.add_argument("--db", default=None, help="database (default: $DEXSTUDIO_DB or "
                                              "demos_db/dexstudio.sqlite)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--every", type=float, default=30.0, help="seconds between progress lines")
    p.add_argument("--timeout", type=float, default=None,
                   help="give up (runs stay queued for a later call) after this many seconds")
    return p.parse_args(argv)


def find_or_launch(store: Store, body) -> tuple[int, bool]:
    """(experiment id, reused): an experiment of the same name and content, else a new one."""
    spec = body.model_dump()
    for record in store.experiments.find(body.name):
        # Through the model, so a spec stored before a field was added (its default then
        # missing from the stored dict) still matches.
        try:
            stored = type(body).model_validate(record.spec).model_dump()
        except ValidationError:
            continue
        if stored == spec:
            return record.id, True
    record, _ = api_call(launch_experiment, body, store, "benchmark", None)
    return record.id, False


def print_table(store: Store, experiment_id: int, name: str, complete: bool = True) -> int:
    """The last line: the experiment's report table as JSON (`complete` false when it
    stopped before every run finished; exit status 1 then)."""
    report = experiment_report(store, experiment_id)
    store.close()
    print(json.dumps({"experiment_id": experiment_id, "name": name, "complete": complete,
                      "table": report["table"]}))
    return 0 if complete else 1


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    settings = Settings(**({"db": args.db} if args.db else {}))
    try:
        body = parse_experiment(read_experiment_file(args.file), args.file)
        store = Store.open(settings.db)
        experiment_id, reused = find_or_launch(store, body)
    except CommandError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"experiment {experiment_id} {body.name!r} in {settings.db}"
          f"{' (reused: its runs continue)' if reused else ''}", flush=True)
    runs = store.runs.list(experiment_id=experiment_id)
    if all(r.status in TERMINAL for r in runs):  # reused and finished: nothing to execute
        return print_table(store, experiment_id, body.name)
    worker = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "worker", "--db", str(settings.db),
         "--concurrency", str(args.workers)], cwd=REPO, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(REPO)})
    start = time.monotonic()
    last_line = 0.0
    complete = True
    try:
        while True:
            runs = store.runs.list(experiment_id=experiment_id)
            done = sum(r.status in TERMINAL for r in runs)
            now = time.monotonic()
            if done == len(runs) or now - last_line >= args.every:
                last_line = now
                running = [r for r in runs if r.status == "running"]
                print(f"{now - start:7.0f} s  {done}/{len(runs)} runs finished; running: "
                      + (", ".join(f"#{r.id} {r.variant} {r.task} seed {r.seed} it "
                                   f"{r.iteration}/{r.iterations}" for r in running) or "-"),
                      flush=True)
            if done == len(runs):
                break
            if worker.poll() is not None:
                print(f"error: the worker exited with status {worker.returncode}",
                      file=sys.stderr)
                complete = False
                break
            if args.timeout is not None and now - start > args.timeout:
                print(f"error: not finished after {args.timeout} s; run again to continue",
                      file=sys.stderr)
                complete = False
                break
            time.sleep(1.0)
    finally:
        if worker.poll() is None:
            worker.send_signal(signal.SIGTERM)  # re-queues a run in progress cleanly
            try:
                worker.wait(timeout=120)
            except subprocess.TimeoutExpired:
                os.killpg(worker.pid, signal.SIGKILL)
                worker.wait()
    return print_table(store, experiment_id, body.name, complete)


if __name__ == "__main__":
    sys.exit(main())
