"""`dexstudio db backup OUT` and `dexstudio db check`: online backup and consistency check of the
SQLite database.

`backup` uses SQLite's online backup API: the copy is a consistent snapshot even while the API
server and workers keep writing (no need to stop them). `check` runs `PRAGMA integrity_check`
and the demo invariants of `backend.store.check`; its exit status is 1 when anything is wrong.
Both print one JSON line last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from backend.commands import CommandError, settings_from
from backend.store import Store, StoreError


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    db = subparsers.add_parser("db", help="back up and check the database")
    sub = db.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    p = sub.add_parser("backup", parents=[common],
                       help="online backup to a new file (safe while the server runs)")
    p.add_argument("output", type=Path, help="file to write (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=cmd_backup)
    p = sub.add_parser("check", parents=[common],
                       help="integrity check and demo consistency (exit status 1 on problems)")
    p.add_argument("--quick", action="store_true",
                   help="skip decoding every demo's arrays (checksums are still checked)")
    p.set_defaults(func=cmd_check)


def _open(args: argparse.Namespace) -> Store:
    settings = settings_from(args)
    if not settings.db.exists():
        raise CommandError(f"database {settings.db} does not exist")
    try:
        return Store.open(settings.db, busy_timeout_s=settings.busy_timeout_s)
    except StoreError as exc:
        raise CommandError(str(exc)) from exc


def cmd_backup(args: argparse.Namespace) -> int:
    from backend.store.check import check_store

    output: Path = args.output
    if output.exists() and not args.force:
        raise CommandError(f"{output} exists; choose a new file or pass --force")
    if output.exists():
        output.unlink()
    output.parent.mkdir(parents=True, exist_ok=True)
    store = _open(args)
    try:
        if output.resolve() == store.path.resolve():
            raise CommandError("the backup file cannot be the database itself")
        store.database.backup(output)
    finally:
        store.close()
    copy = Store.open(output)
    try:
        report = check_store(copy, decode=False)
    finally:
        copy.close()
    print(f"backed up {store.path} → {output} ({output.stat().st_size} bytes, "
          f"{report.demos} demos, integrity {report.integrity})")
    print(json.dumps({"backup": str(output), "bytes": output.stat().st_size,
                      "demos": report.demos, "integrity": report.integrity, "ok": report.ok}))
    return 0 if report.ok else 1


def cmd_check(args: argparse.Namespace) -> int:
    from backend.store.check import check_store

    store = _open(args)
    try:
        report = check_store(store, decode=not args.quick)
    finally:
        store.close()
    print(f"{store.path}: integrity {report.integrity}, {report.demos} demos, "
          f"{'no problems' if report.ok else 'PROBLEMS FOUND'}")
    print(json.dumps(report.to_dict()))
    return 0 if report.ok else 1
