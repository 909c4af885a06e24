"""`dexstudio worker`: execute queued training runs (locally, or on a Ray cluster)."""

from __future__ import annotations

import argparse

from backend.commands import CommandError, settings_from


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("worker", parents=[common], help="execute queued training runs")
    p.add_argument("--concurrency", type=int, default=1, help="runs executed at once (processes)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="execute runs in this process (local) or on a Ray cluster")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (with --backend ray), e.g. 127.0.0.1:6379")
    p.set_defaults(func=cmd_worker)


def cmd_worker(args: argparse.Namespace) -> int:
    from workers.worker import run_workers

    if not 1 <= args.concurrency <= 64:
        raise CommandError(f"--concurrency must be in [1, 64], got {args.concurrency}")
    if args.ray_address and args.backend != "ray":
        raise CommandError("--ray-address needs --backend ray")
    options = {"address": args.ray_address} if args.backend == "ray" else {}
    return run_workers(settings_from(args), args.concurrency, args.backend, options)
