"""`dexstudio worker`: execute queued training runs (locally, or on a Ray cluster)."""

from __future__ import annotations

import argparse
import os

from backend.commands import CommandError, settings_from


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("worker", parents=[common], help="execute queued training runs")
    p.add_argument("--concurrency", type=int, default=1, help="runs executed at once (processes)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="execute runs in this process (local) or on a Ray cluster")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (with --backend ray), e.g. 127.0.0.1:6379")
    p.add_argument("--nice", type=int, default=0, metavar="N",
                   help="lower this process's CPU priority by N (0-19) before training; "
                        "`serve` starts its local workers with DEXSTUDIO_WORKER_NICE (10)")
    p.set_defaults(func=cmd_worker)


def cmd_worker(args: argparse.Namespace) -> int:
    from workers.worker import run_workers

    if not 1 <= args.concurrency <= 64:
        raise CommandError(f"--concurrency must be in [1, 64], got {args.concurrency}")
    if args.ray_address and args.backend != "ray":
        raise CommandError("--ray-address needs --backend ray")
    if not 0 <= args.nice <= 19:
        raise CommandError(f"--nice must be in [0, 19], got {args.nice}")
    if args.nice:
        os.nice(args.nice)  # inherited by the run processes it starts
    options = {"address": args.ray_address} if args.backend == "ray" else {}
    return run_workers(settings_from(args), args.concurrency, args.backend, options)
