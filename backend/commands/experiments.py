"""`dexstudio experiments launch FILE | list | report ID`: named sweeps (tasks × variants ×
seeds) queued as ordinary runs for the workers, and their report table.

An experiment file is JSON (or YAML, with PyYAML installed) in the shape of
`POST /api/experiments` (README "Experiments"); the shipped ones are in `experiments/`.
Validation is the REST API's own (`plan_experiment`), so a file the CLI accepts the server
accepts, and an error names the field the same way (`variants.1.config.step_size`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from backend.commands import CommandError, fmt_value, settings_from
from backend.core.strict_json import StrictJSONError, check_numbers, strict_loads


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("experiments", parents=[common],
                              help="experiments: sweeps of queued runs and their reports")
    sub = p.add_subparsers(dest="experiments_command", metavar="ACTION", required=True)
    launch = sub.add_parser("launch", parents=[common], help="queue an experiment file's runs")
    launch.add_argument("file", help="experiment file (.json, or .yaml/.yml with PyYAML)")
    launch.add_argument("--dry-run", action="store_true",
                        help="validate and list the runs without queuing anything")
    launch.set_defaults(func=cmd_launch)
    collect = sub.add_parser(
        "collect", parents=[common], help="file existing runs as an experiment (for its report)",
        description="File runs that exist already (dexstudio train, single queued runs) as a new "
                    "experiment, one variant per --variant, so that they get the report, its "
                    "figures (--format png|svg) and the comparison a launched sweep gets. "
                    "Nothing is re-run or copied.")
    collect.add_argument("name")
    collect.add_argument("--variant", action="append", required=True, metavar="LABEL=IDS",
                         help="a variant and its runs, e.g. 'AIRL for recordings=13,14,15' "
                              "(repeatable)")
    collect.add_argument("--description", default="")
    collect.set_defaults(func=cmd_collect)
    card = sub.add_parser(
        "scorecard", parents=[common], help="the thesis reproduction scorecard from stored runs",
        description="One row per thesis figure and table: its claim, what the latest stored "
                    "experiment of its file measured (median and spread over seeds) and the "
                    "verdict, computed by the checks of the scorecard file. Writes Markdown "
                    "(-o FILE.md) and prints the rows as JSON last.")
    card.add_argument("--file", type=Path, default=None,
                      help="scorecard file (default experiments/scorecard/thesis.json)")
    card.add_argument("-o", "--output", type=Path, default=None,
                      help="Markdown file to write (replaced: it is generated)")
    card.set_defaults(func=cmd_scorecard)
    listing = sub.add_parser("list", parents=[common], help="experiments and their run counts")
    listing.set_defaults(func=cmd_list)
    report = sub.add_parser("report", parents=[common], help="an experiment's report table")
    report.add_argument("experiment_id", type=int)
    report.add_argument("--format", choices=("table", "json", "csv", "html", "png", "svg"),
                        default="table",
                        help="table: lines and the table as JSON last (default); json: the "
                             "whole report as one JSON line; csv: the table as CSV; html: the "
                             "shareable report (table and figures in one offline file, -o); "
                             "png / svg: each figure as an image in a new folder (-o), with "
                             "figures.json naming the experiment, database and commit")
    report.add_argument("-o", "--output", type=Path, default=None,
                        help="with --format html: the file to write; png / svg: the folder "
                             "(never overwritten)")
    report.set_defaults(func=cmd_report)


def read_experiment_file(path: str | Path) -> dict[str, Any]:
    """The experiment file's content as a dict (JSON, or YAML if PyYAML is installed)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CommandError(f"cannot read experiment file {path}: {exc}") from exc
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as exc:
            raise CommandError(f"{path} is YAML and PyYAML is not installed "
                               "(pip install pyyaml, or write the file as JSON)") from exc
        try:
            data = check_numbers(yaml.safe_load(text))  # YAML has .nan and .inf too
        except StrictJSONError as exc:
            raise CommandError(f"{path}: {'.'.join(map(str, exc.path))}: {exc}") from exc
        except yaml.YAMLError as exc:
            raise CommandError(f"{path} is not valid YAML: {exc}") from exc
    else:
        try:
            data = strict_loads(text)
        except StrictJSONError as exc:
            raise CommandError(f"{path}: {'.'.join(map(str, exc.path))}: {exc}") from exc
        except json.JSONDecodeError as exc:
            raise CommandError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise CommandError(f"{path}: an experiment file holds one object, got "
                           f"{type(data).__name__}")
    return data


def _where(loc: list[Any]) -> str:
    return ".".join(str(p) for p in loc if p != "body")


def parse_experiment(data: dict[str, Any], origin: str) -> Any:
    """An `ExperimentCreate` from a file's dict; CommandError naming the bad field."""
    from pydantic import ValidationError

    from backend.api.schemas import ExperimentCreate

    try:
        return ExperimentCreate.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{_where(list(e['loc']))}: {e['msg']}" for e in exc.errors())
        raise CommandError(f"{origin}: {problems}") from exc


def api_call(fn: Any, *args: Any) -> Any:
    """Call an API function, its 422s turned into a CommandError naming the field."""
    from fastapi import HTTPException

    try:
        return fn(*args)
    except HTTPException as exc:
        detail = exc.detail
        if isinstance(detail, list):
            detail = "; ".join(f"{_where(d.get('loc', []))}: {d.get('msg')}" for d in detail)
        raise CommandError(str(detail)) from exc


def open_store(args: argparse.Namespace) -> Any:
    from backend.store import Store

    return Store.open(settings_from(args).db)


def cmd_launch(args: argparse.Namespace) -> int:
    from backend.api.routes.experiments import launch_experiment, plan_experiment, plan_public

    body = parse_experiment(read_experiment_file(args.file), args.file)
    store = open_store(args)
    try:
        if args.dry_run:
            plan = plan_public(api_call(plan_experiment, body, store, "cli"), body)
            for run in plan.runs:
                print(f"  {run.variant:<40} {run.task:<9} seed {run.seed:<3} {run.algo:<5} "
                      f"{run.iterations} iterations"
                      + (f"  (reward of {run.fixed_reward_of!r} seed {run.reward_source_seed})"
                         if run.fixed_reward_of else ""))
            print(json.dumps({"dry_run": True, "name": body.name, "runs": plan.count}))
            return 0
        record, ids = api_call(launch_experiment, body, store, "cli", None)
    finally:
        store.close()
    print(f"experiment {record.id} {record.name!r}: {len(ids)} runs queued "
          f"(runs {ids[0]}–{ids[-1]}); start workers with `dexstudio worker` or `dexstudio serve`")
    print(json.dumps({"experiment_id": record.id, "name": record.name, "runs": len(ids),
                      "run_ids": ids}))
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from backend.store import NotFound

    variants: dict[str, list[int]] = {}
    for text in args.variant:
        label, sep, ids = text.rpartition("=")
        try:
            members = [int(i) for i in ids.split(",") if i.strip()]
        except ValueError:
            members = []
        if not sep or not label.strip() or not members:
            raise CommandError(f"--variant {text!r}: expected LABEL=RUN_IDS, e.g. 'DAPG=3,4,5'")
        if label in variants:
            raise CommandError(f"--variant {label!r} is given twice")
        variants[label.strip()] = members
    store = open_store(args)
    try:
        experiment_id = store.experiments.collect(args.name, variants, "cli",
                                                  description=args.description)
    except (NotFound, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    finally:
        store.close()
    print(f"experiment {experiment_id}: {args.name}, {sum(map(len, variants.values()))} runs "
          f"in {len(variants)} variant(s); report: dexstudio experiments report {experiment_id}")
    print(json.dumps({"experiment_id": experiment_id, "name": args.name,
                      "variants": variants}))
    return 0


def cmd_scorecard(args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    from backend.core.config import experiments_dir
    from backend.store.report_figures import shown_path, source_commit
    from backend.store.scorecard import ScorecardError, load_rows, markdown, scorecard

    path = args.file or experiments_dir() / "scorecard" / "thesis.json"
    store = open_store(args)
    try:
        spec = load_rows(path)
        rows = scorecard(store, spec, experiments_dir())
    except ScorecardError as exc:
        raise CommandError(str(exc)) from exc
    finally:
        store.close()
    for row in rows:
        print(f"{row['figure']:<10} {row['verdict']}")
    if args.output is not None:
        args.output.write_text(markdown(
            rows, title=spec.get("title", "Scorecard"), database=shown_path(settings_from(args).db),
            commit=source_commit(), made_at=datetime.now(UTC).isoformat(timespec="seconds")),
            encoding="utf-8")
    print(json.dumps({"file": str(path), "output": None if args.output is None else str(args.output),
                      "rows": [{k: row.get(k) for k in ("figure", "verdict", "experiment",
                                                        "experiment_id", "checks")}
                               for row in rows]}))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = open_store(args)
    try:
        records = store.experiments.list()
    finally:
        store.close()
    for r in records:
        counts = ", ".join(f"{n} {s}" for s, n in sorted(r.status_counts.items()))
        print(f"{r.id:>4}  {r.name}  [{counts or 'no runs'}]  {r.created_at}")
    print(json.dumps([{"id": r.id, "name": r.name, "runs": r.runs,
                       "status_counts": r.status_counts} for r in records]))
    return 0


def _cell(value: Any) -> str:
    return fmt_value(value, 3)


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60} min" if minutes >= 60 else f"{minutes} min"


def progress_line(progress: dict[str, Any]) -> str:
    """"312 of 960 iterations done; about 2 h 40 min left at the recent pace (243 per hour)",
    and its variants for a finished sweep, one just started and one no worker serves."""
    done, total = progress["iterations_done"], progress["iterations_total"]
    line = f"{done} of {total} iterations done"
    if done >= total:
        return line
    if progress["stalled"]:
        return line + "; none written lately: is a worker running (`dexstudio worker`)?"
    if progress["eta_s"] is None:
        return line + "; too few written yet for a pace"
    return (line + f"; about {_duration(progress['eta_s'])} left at the recent pace "
            f"({progress['iterations_per_hour']:.0f} per hour)")


def _range(row: dict[str, Any], threshold: int) -> str:
    """"[min–max] " of the runs that reached the threshold, "" if none did."""
    low = row[f"iters_to_{threshold}_min"]
    return "" if low is None else f"[{_cell(low)}–{_cell(row[f'iters_to_{threshold}_max'])}] "


def cmd_report(args: argparse.Namespace) -> int:
    from backend.store import NotFound
    from backend.store.reports import experiment_report, table_csv

    store = open_store(args)
    try:
        report = experiment_report(store, args.experiment_id)
    except NotFound as exc:
        raise CommandError(str(exc)) from exc
    finally:
        store.close()
    if args.format == "csv":
        print(table_csv(report["table"]), end="")
        return 0
    if args.format == "html":
        from backend.store.report_html import report_html

        if args.output is None:
            raise CommandError("--format html writes a file: give -o FILE.html")
        if args.output.exists():
            raise CommandError(f"{args.output} exists; give another -o (nothing was written)")
        args.output.write_text(report_html(report), encoding="utf-8")
        print(json.dumps({"experiment_id": args.experiment_id, "file": str(args.output),
                          "bytes": args.output.stat().st_size}))
        return 0
    if args.format in ("png", "svg"):
        from backend.store.report_figures import FigureError, write_images

        if args.output is None:
            raise CommandError(f"--format {args.format} writes a folder of images: give -o DIR")
        try:
            made = write_images(report, args.output, args.format,
                                database=str(settings_from(args).db))
        except FigureError as exc:
            raise CommandError(str(exc)) from exc
        print(f"wrote {len(made['figures'])} figure(s) to {args.output}")
        print(json.dumps({"experiment_id": args.experiment_id, "folder": made["folder"],
                          "files": [f["file"] for f in made["figures"]],
                          "commit": made["commit"]}))
        return 0
    if args.format == "json":
        print(json.dumps(report))
        return 0
    print(f"experiment {args.experiment_id}: {report['experiment']['name']}")
    print(f"  {progress_line(report['progress'])}")
    width = max((len(row["variant"]) for row in report["table"]), default=0)  # names line up
    for row in report["table"]:
        line = (f"  {row['variant']:<{width}} {row['task']:<9} {row['succeeded']}/{row['runs']} done"
                f"  final success {_cell(row['final_success_mean'])} ± "
                f"{_cell(row['final_success_std'])} (n={row['final_success_n']})"
                f"  to 90 %: {_cell(row['iters_to_90_median'])} {_range(row, 90)}"
                f"({row['reached_90']})")
        if row["fixed_reward_n"] is not None:  # fixed-reward variants and their controls
            line += (f"  Table 5.1 figure {_cell(row['fixed_reward_return_mean'])} ± "
                     f"{_cell(row['fixed_reward_return_std'])} (thesis "
                     f"{_cell(row['thesis_value'])}; best mean return "
                     f"{_cell(row['fixed_reward_best_mean_return_mean'])} ± "
                     f"{_cell(row['fixed_reward_best_mean_return_std'])})")
        print(line)
    print(json.dumps({"experiment_id": args.experiment_id, "table": report["table"]}))
    return 0
