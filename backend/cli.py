"""The `dexstudio` command line: one sub-command module per area under `backend.commands`.

Every command accepts `--db PATH` (default: `DEXSTUDIO_DB` or `demos_db/dexstudio.sqlite`).
Commands that produce results print human-readable lines and, last, one JSON line that other
tools can read.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from importlib import metadata

from backend.commands import CommandError

# Each module defines `register(subparsers, common)`; order = order in `--help`.
COMMAND_MODULES = (
    "backend.commands.serve",
    "backend.commands.demos",
    "backend.commands.datasets",
    "backend.commands.train",
    "backend.commands.experiments",
    "backend.commands.policies",
    "backend.commands.worker",
    "backend.commands.retarget",
    "backend.commands.render",
    "backend.commands.tokens",
    "backend.commands.db",
)


def _version() -> str:
    try:
        return metadata.version("dexstudio")
    except metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def _global_options(parser: argparse.ArgumentParser, default: object) -> None:
    parser.add_argument("--db", default=default,
                        help="SQLite database file (default: $DEXSTUDIO_DB or demos_db/dexstudio.sqlite)")
    parser.add_argument("-v", "--verbose", action="store_true", default=default,
                        help="debug logging")


def build_parser() -> argparse.ArgumentParser:
    # --db and -v work before the sub-command and after it: the sub-commands' copies leave the
    # attribute alone unless given (SUPPRESS), so a value given before is not reset.
    common = argparse.ArgumentParser(add_help=False)
    _global_options(common, argparse.SUPPRESS)
    parser = argparse.ArgumentParser(
        prog="dexstudio",
        description="DexStudio: demonstrations and learning for the Adroit hand.")
    parser.add_argument("--version", action="version", version=f"dexstudio {_version()}")
    _global_options(parser, None)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # an area not built yet
                continue
            raise
        module.register(subparsers, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
