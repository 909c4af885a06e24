"""`dexstudio datasets create|list|show|export`: named, versioned, immutable demo sets that
runs cite as `--demos dataset:NAME@VERSION` (backend/store/datasets.py)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from backend.commands import CommandError, settings_from
from backend.commands.demos import add_lerobot_video_options, export_lerobot_folder
from backend.store import NotFound, Store
from backend.store.demos import DemoValidationError
from backend.store.formats import EXTENSIONS, FORMATS


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    datasets = subparsers.add_parser("datasets", help="versioned, immutable demo sets for runs")
    sub = datasets.add_subparsers(dest="datasets_command", metavar="ACTION", required=True)
    p = sub.add_parser("create", parents=[common],
                       help="freeze the demos a selector chooses now as NAME's next version")
    p.add_argument("name", help="1-64 letters, digits, _ . -")
    p.add_argument("--task", required=True)
    p.add_argument("--demos", default="all", metavar="SELECTOR",
                   help="ids:1,2 | tag:NAME | source:NAME | success | dataset:NAME@V, joined "
                        "with + (default: every demo of the task)")
    p.add_argument("--description", default="")
    p.set_defaults(func=cmd_create)
    p = sub.add_parser("list", parents=[common], help="every version of every dataset")
    p.add_argument("--task", default=None)
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("show", parents=[common], help="one version, with its demo ids and hash")
    p.add_argument("reference", metavar="NAME[@VERSION]")
    p.set_defaults(func=cmd_show)
    p = sub.add_parser("export", parents=[common],
                       help="write a dataset's demos to one file (or a LeRobot dataset folder)")
    p.add_argument("reference", metavar="NAME[@VERSION]")
    p.add_argument("--format", choices=(*FORMATS, "lerobot"), default="npz")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="the file to write; for lerobot the new dataset folder")
    add_lerobot_video_options(p)
    p.set_defaults(func=cmd_export)


def _resolve(store: Store, reference: str):
    try:
        return store.datasets.resolve(reference)
    except (NotFound, DemoValidationError) as exc:
        raise CommandError(str(exc)) from exc


def cmd_create(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    try:
        record = store.datasets.create(args.name, args.task, args.demos,
                                       description=args.description, owner="cli")
    except (NotFound, DemoValidationError) as exc:
        raise CommandError(str(exc)) from exc
    finally:
        store.close()
    print(f"dataset {record.reference}: {len(record.demo_ids)} {record.task} demo(s), "
          f"sha256 {record.content_hash[:16]}…; train on it with --demos dataset:{record.reference}")
    print(json.dumps(record.to_dict()))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    try:
        for r in store.datasets.list(task=args.task):
            print(f"{r.reference:<32}{r.task:<10}{len(r.demo_ids):>5} demos  "
                  f"{r.content_hash[:12]}  {r.created_at}  {r.selector}")
    finally:
        store.close()
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    store = Store.open(settings_from(args).db)
    try:
        print(json.dumps(_resolve(store, args.reference).to_dict()))
    finally:
        store.close()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from backend.store.transfer import export_demos

    store = Store.open(settings_from(args).db)
    try:
        record = _resolve(store, args.reference)
        if args.format == "lerobot":
            return export_lerobot_folder(args, store, record.demo_ids, what={
                "dataset": record.reference, "content_hash": record.content_hash})
        data = export_demos(store, record.demo_ids, args.format)
    finally:
        store.close()
    output = args.output if args.output.suffix else args.output.with_suffix(
        "." + EXTENSIONS[args.format])
    if output.exists():
        raise CommandError(f"{output} exists; give another --output (nothing was written)")
    output.write_bytes(data)
    print(json.dumps({"dataset": record.reference, "content_hash": record.content_hash,
                      "demos": len(record.demo_ids), "format": args.format, "file": str(output)}))
    return 0
