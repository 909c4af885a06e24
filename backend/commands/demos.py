"""`dexstudio demos ...`: import, list, show, export, replay, tag and delete demonstrations
(files in our formats, DAPG pickles, and Minari datasets)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from backend.commands import CommandError, progress_bar, say, settings_from
from backend.store import NotFound, Store, StoreError
from backend.store.demos import DemoMeta, DemoValidationError, check_tags
from backend.store.formats import EXPORT_FORMATS, EXTENSIONS, FORMATS, FormatError, detect_format


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    demos = subparsers.add_parser("demos", help="manage stored demonstrations")
    sub = demos.add_subparsers(dest="demos_command", metavar="ACTION", required=True)

    p = sub.add_parser(
        "import", parents=[common], help="import a DAPG pickle / NPZ / JSON file or a Minari dataset",
        description="Import every demo of a file, or every episode of a local Minari dataset "
                    "(ours, or one in the layout of D4RL's Adroit datasets), all-or-nothing.")
    p.add_argument("file", type=Path, metavar="PATH_OR_ID",
                   help="a demo file; a Minari dataset folder (or its data/ folder); or a Minari "
                        "dataset id in $MINARI_DATASETS_PATH (default ~/.minari/datasets). "
                        "Nothing is downloaded")
    p.add_argument("--task", default=None,
                   help="the demos' task (required for files; a Minari dataset's env names it)")
    p.add_argument("--demonstrator", default=None, help="name stored with every imported demo")
    p.add_argument("--format", choices=(*FORMATS, "minari"), default=None,
                   help="default: minari for a folder or dataset id, else from the file name")
    p.add_argument("--tag", action="append", default=[], help="tag to add (repeatable)")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("list", parents=[common], help="list stored demos")
    p.add_argument("--task", default=None)
    p.add_argument("--source", default=None)
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("export", parents=[common], help="export demos to one file or a Minari dataset")
    p.add_argument("--task", required=True)
    p.add_argument("--format", choices=EXPORT_FORMATS, required=True)
    p.add_argument("--demos", default=None, help="selector: all, ids:1,2, tag:NAME, source:NAME, success")
    p.add_argument("-o", "--output", "--out", type=Path, required=True,
                   help="the file to write; for lerobot the new dataset folder; for minari the "
                        "datasets root folder the dataset goes "
                        "into (as OUT/DATASET_ID, what minari.load_dataset(DATASET_ID) reads with "
                        "MINARI_DATASETS_PATH=OUT)")
    p.add_argument("--dataset-id", default=None,
                   help="minari: the dataset id (default dexstudio/TASK/demos-v0)")
    add_lerobot_video_options(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("replay", parents=[common],
                       help="replay every demo of a task open-loop from its initial state")
    p.add_argument("--task", required=True)
    p.add_argument("--demos", default=None, help="selector (default: all demos of the task)")
    p.add_argument("--save", action="store_true",
                   help="store each replay as a new demo (source replay): the same actions "
                        "with the states this simulator gives them, from the episode's start")
    p.add_argument("--tag", action="append", default=[],
                   help="tag for the saved replays (repeatable; with --save)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("tag", parents=[common], help="set a demo's tags and/or notes")
    p.add_argument("id", type=int)
    p.add_argument("--tags", default=None, help="comma-separated tags (replaces existing)")
    p.add_argument("--notes", default=None)
    p.set_defaults(func=cmd_tag)

    p = sub.add_parser("delete", parents=[common], help="delete demos by id")
    p.add_argument("ids", type=int, nargs="+")
    p.set_defaults(func=cmd_delete)
    p = sub.add_parser("trim", parents=[common],
                       help="keep steps [start, stop) of a demo as a new demo (lineage kept)")
    p.add_argument("id", type=int)
    p.add_argument("--start", type=int, default=0, help="first step kept (default 0)")
    p.add_argument("--stop", type=int, required=True, help="one past the last step kept")
    p.set_defaults(func=cmd_trim)
    p = sub.add_parser("label", parents=[common],
                       help="set or correct a demo's success label and/or rating (history kept)")
    p.add_argument("id", type=int)
    p.add_argument("--success", choices=("true", "false"), default=None)
    p.add_argument("--rating", type=int, default=None, help="1-5")
    p.set_defaults(func=cmd_label)
    p = sub.add_parser("history", parents=[common], help="a demo's label changes and trims")
    p.add_argument("id", type=int)
    p.set_defaults(func=cmd_history)
    p = sub.add_parser("quality", parents=[common],
                       help="each demo's quality verdict (good / trim / re-record) and why")
    p.add_argument("--task", default=None)
    p.add_argument("--demos", default="all", metavar="SELECTOR", help="with --task")
    p.add_argument("--recompute", action="store_true",
                   help="compute the reports again (demos stored before they existed have none)")
    p.set_defaults(func=cmd_quality)

    try:
        from backend.commands.policies import register_generate
    except ModuleNotFoundError as exc:
        if exc.name != "backend.commands.policies":
            raise
    else:
        register_generate(sub, common)


def open_store(args: argparse.Namespace) -> Store:
    try:
        return Store.open(settings_from(args).db)
    except StoreError as exc:
        raise CommandError(str(exc)) from exc


def _is_minari(args: argparse.Namespace) -> bool:
    from backend.store.minari_format import check_dataset_id

    if args.format is not None:
        return args.format == "minari"
    if args.file.is_dir():
        return True
    if args.file.exists():
        return False
    try:  # not a path: a dataset id in the local Minari root?
        check_dataset_id(str(args.file))
    except FormatError:
        return False
    return True


def cmd_import(args: argparse.Namespace) -> int:
    from backend.store.transfer import import_demos, import_minari

    if _is_minari(args):
        store = open_store(args)
        try:
            task, dataset_id, ids = import_minari(store, args.file, args.task,
                                                  demonstrator=args.demonstrator, tags=args.tag)
        except (FormatError, StoreError, ValueError) as exc:
            raise CommandError(f"{args.file}: {exc} (nothing was imported)") from exc
        print(f"imported {len(ids)} episode(s) of Minari dataset {dataset_id} into {store.path}")
        print(json.dumps({"task": task, "ids": ids, "dataset_id": dataset_id}))
        return 0
    if not args.file.is_file():
        raise CommandError(f"no such file: {args.file}")
    if args.task is None:
        raise CommandError(f"{args.file}: give the demos' task (--task)")
    data = args.file.read_bytes()
    store = open_store(args)
    try:
        fmt = args.format or detect_format(args.file.name, data)
        ids = import_demos(store, data, fmt, args.task, demonstrator=args.demonstrator,
                           tags=args.tag)
    except (FormatError, StoreError, ValueError) as exc:
        raise CommandError(f"{args.file}: {exc} (nothing was imported)") from exc
    print(f"imported {len(ids)} demo(s) into {store.path}")
    print(json.dumps({"task": args.task, "ids": ids}))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = open_store(args)
    records = store.demos.list(task=args.task, source=args.source)
    if args.json:
        for r in records:
            print(json.dumps(r.to_dict()))
        return 0
    print(f"{'id':>5}  {'task':<9}{'source':<10}{'demonstrator':<18}{'len':>5}  {'success':<8}"
          f"{'score':>9}  created")
    for r in records:
        ok = "?" if r.success is None else ("yes" if r.success else "no")
        print(f"{r.id:>5}  {r.task:<9}{r.source:<10}{r.demonstrator[:17]:<18}{r.length:>5}  "
              f"{ok:<8}{r.score:>9.1f}  {r.created_at[:19]}")
    print(f"{len(records)} demo(s)")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from backend.store.transfer import export_demos

    if args.dataset_id is not None and args.format != "minari":
        raise CommandError("--dataset-id names a Minari dataset: give --format minari too")
    store = open_store(args)
    try:
        ids = store.demos.select(args.task, args.demos)
        if not ids:
            raise CommandError(f"no {args.task} demos match {args.demos or 'all'}")
        if args.format == "minari":
            return _export_minari(args, store, ids)
        if args.format == "lerobot":
            return export_lerobot_folder(args, store, ids, what={"task": args.task})
        data = export_demos(store, ids, args.format)
    except (StoreError, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    output = args.output
    if output.suffix == "":
        output = output.with_suffix("." + EXTENSIONS[args.format])
    output.write_bytes(data)
    print(f"wrote {len(ids)} demo(s) to {output} ({len(data)} bytes)")
    print(json.dumps({"task": args.task, "demos": len(ids), "format": args.format,
                      "file": str(output)}))
    return 0


def add_lerobot_video_options(p: argparse.ArgumentParser) -> None:
    """The video options of a LeRobot export (`demos export`, `datasets export`)."""
    p.add_argument("--no-video", action="store_true",
                   help="lerobot: no observation.images video (state, action, reward only)")
    p.add_argument("--camera", default=None,
                   help="lerobot: the video's camera (default studio, the studio's view)")
    p.add_argument("--size", default=None, help="lerobot: the video's WIDTHxHEIGHT (default 320x240)")


def export_lerobot_folder(args: argparse.Namespace, store: Store, ids: list[int], *,
                          what: dict[str, object]) -> int:
    """Write `ids` as a LeRobotDataset folder at args.output and report it (one JSON line)."""
    from backend.sim.render import RenderError, RenderOptionError, RenderOptions
    from backend.store.transfer import export_lerobot

    try:
        video = None if args.no_video else RenderOptions.from_text(camera=args.camera,
                                                                   size=args.size)
        result = export_lerobot(store, ids, args.output, video=video)
    except (RenderOptionError, RenderError, FormatError) as exc:
        raise CommandError(str(exc)) from exc
    print(f"wrote {result.episodes} demo(s), {result.frames} frames, as a LeRobot dataset "
          f"({result.to_dict()['codebase_version']}) to {result.path}")
    print(json.dumps({**what, "demos": len(ids), "format": "lerobot", **result.to_dict()}))
    return 0


def _export_minari(args: argparse.Namespace, store: Store, ids: list[int]) -> int:
    from backend.store.transfer import export_minari

    dataset_id, folder = export_minari(store, ids, args.output, args.dataset_id)
    print(f"wrote {len(ids)} demo(s) as Minari dataset {dataset_id} to {folder}; load it with "
          f"MINARI_DATASETS_PATH={args.output} and minari.load_dataset({dataset_id!r})")
    print(json.dumps({"task": args.task, "demos": len(ids), "format": "minari",
                      "dataset_id": dataset_id, "root": str(args.output), "path": str(folder)}))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from backend.sim.env import Simulation
    from backend.sim.replay import replay
    from backend.sim.tasks import load

    store = open_store(args)
    try:
        tasks = {"position": load(args.task)}
        ids = store.demos.select(args.task, args.demos)
    except (KeyError, ValueError, StoreError) as exc:
        raise CommandError(str(exc)) from exc
    if args.tag and not args.save:
        raise CommandError("--tag names the saved replays: give --save too")
    try:
        tags = check_tags([t.strip() for t in args.tag])
    except DemoValidationError as exc:
        raise CommandError(str(exc)) from exc
    # The originals' metadata (their control mode; the saved copies'), in one query.
    records = {r.id: r for r in store.demos.list(task=args.task, ids=ids)}
    sims = {"position": Simulation(tasks["position"])}
    successes = 0
    replayed = 0
    to_save = []
    bar = progress_bar(len(ids), f"replay {args.task}", "demo")
    for demo_id in ids:
        bar.update(1)
        demo = store.demos.load(demo_id)
        if not demo.init_state:
            print(f"demo {demo_id}: no initial state, skipped", file=sys.stderr)
            continue
        # A demo replays in the MDP it was recorded in (velocity control: velocity servos).
        control = records[demo_id].control_mode
        if control not in sims:
            tasks[control] = load(args.task, control=control)
            sims[control] = Simulation(tasks[control])
        task = tasks[control]
        result = replay(task, demo, sims[control])
        ok = task.episode_success(result.goal_achieved)
        successes += int(ok)
        replayed += 1
        say(f"demo {demo_id}: {result.success_steps} success steps of {result.length}"
            f"{'  (success)' if ok else ''}")
        if args.save:
            record = records[demo_id]
            if record.source == "replay":  # replaying is deterministic: it would be a copy
                print(f"demo {demo_id}: a replay itself, not stored again", file=sys.stderr)
                continue
            to_save.append((result, DemoMeta(
                task=args.task, demonstrator=record.demonstrator, source="replay",
                control_mode=record.control_mode, pso_enabled=record.pso_enabled,
                pso_settings=record.pso_settings, tags=tags,
                notes=f"open-loop replay of demo {demo_id} ({record.source}) in this simulator",
                extra={"replay_of": demo_id})))
    bar.close()
    summary: dict = {"task": args.task, "demos": replayed, "successes": successes}
    if args.save:
        # One transaction: every replay is stored, or none.
        summary["saved_ids"] = store.demos.add_many(to_save) if to_save else []
    print(json.dumps(summary))
    return 0


def cmd_tag(args: argparse.Namespace) -> int:
    store = open_store(args)
    tags = None if args.tags is None else [t.strip() for t in args.tags.split(",") if t.strip()]
    try:
        record = store.demos.update(args.id, tags=tags, notes=args.notes)
    except (NotFound, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    print(json.dumps({"id": record.id, "tags": record.tags, "notes": record.notes}))
    return 0


def cmd_trim(args: argparse.Namespace) -> int:
    store = open_store(args)
    try:
        new_id = store.demos.trim(args.id, args.start, args.stop, who="cli")
        record = store.demos.get(new_id)
    except (NotFound, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    print(f"demo {new_id}: steps [{args.start}, {args.stop}) of demo {args.id}, "
          f"{(record.quality or {}).get('summary', '')}")
    print(json.dumps({"id": new_id, "trimmed_from": args.id, "start": args.start,
                      "stop": args.stop, "length": record.length, "success": record.success}))
    return 0


def cmd_label(args: argparse.Namespace) -> int:
    if args.success is None and args.rating is None:
        raise CommandError("give --success true|false and/or --rating 1-5")
    store = open_store(args)
    try:
        record = store.demos.label(args.id, success=None if args.success is None
                                   else args.success == "true", rating=args.rating, who="cli")
    except (NotFound, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    print(json.dumps({"id": record.id, "success": record.success, "rating": record.rating}))
    return 0


def cmd_history(args: argparse.Namespace) -> int:
    store = open_store(args)
    try:
        entries = store.demos.history(args.id)
    except NotFound as exc:
        raise CommandError(str(exc)) from exc
    for entry in entries:
        print(json.dumps(entry))
    return 0


def cmd_quality(args: argparse.Namespace) -> int:
    store = open_store(args)
    try:
        ids = (store.demos.select(args.task, args.demos) if args.task
               else [r.id for r in store.demos.list()])
        written = store.demos.recompute_quality(ids, only_missing=not args.recompute)
        records = store.demos.list(ids=ids)
    except (StoreError, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    counts: dict[str, int] = {}
    for r in records:
        verdict = (r.quality or {}).get("verdict", "none")
        counts[verdict] = counts.get(verdict, 0) + 1
        print(f"{r.id:>5}  {r.task:<9}{verdict:<10}{(r.quality or {}).get('summary', '')}")
    print(json.dumps({"demos": len(records), "computed": written, "verdicts": counts}))
    return 0


def cmd_delete(args: argparse.Namespace) -> int:
    store = open_store(args)
    for demo_id in args.ids:
        try:
            store.demos.delete(demo_id)
        except (NotFound, ValueError) as exc:  # ValueError: DemoInUse, a dataset holds it
            raise CommandError(str(exc)) from exc
        print(f"deleted demo {demo_id}")
    return 0
