"""The docs site's generated references: every `dexstudio` command with its options, from the
argparse parsers themselves, and every REST operation, from the app's OpenAPI schema. The
docs build (docs/hooks.py) writes them into docs/reference/, so neither can go stale: a
command or route added without docs still appears, and `make test` builds the site strictly.
"""

from __future__ import annotations

import argparse
import re
from typing import Any


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser, str]]:
    found = []
    for action in parser._actions:  # argparse keeps no public view of its sub-parsers
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            found += [(name, sub, helps.get(name, "")) for name, sub in action.choices.items()]
    return found


def _options(parser: argparse.ArgumentParser) -> list[str]:
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
            continue
        names = ", ".join(f"`{o}`" for o in action.option_strings) or f"`{action.dest}`"
        if action.metavar and action.option_strings:
            names += f" `{action.metavar}`"
        elif action.choices and action.option_strings:
            names += " `{" + ",".join(map(str, action.choices)) + "}`"
        text = (action.help or "").replace("|", "\\|").replace("\n", " ")
        if action.default not in (None, argparse.SUPPRESS, False) and "default" not in text:
            text += f" (default `{action.default}`)"
        rows.append(f"| {names} | {text} |")
    return rows


def cli_reference_markdown(parser: argparse.ArgumentParser) -> str:
    """Markdown: one section per command and sub-command of `parser` (backend.cli's
    `build_parser()`, which the docs hook passes: the CLI is the layer above this one), its
    help and its options."""
    out = ["Generated from the `dexstudio` parsers at build time. Every command takes `--db "
           "PATH` (default `$DEXSTUDIO_DB` or `demos_db/dexstudio.sqlite`) and `-v`, before or "
           "after its name; commands that compute something print one JSON line last.", ""]

    def walk(parser: argparse.ArgumentParser, path: str, level: int, summary: str) -> None:
        out.append(f"{'#' * level} `{path}`")
        out.append("")
        if summary or parser.description:
            out.extend([summary or parser.description or "", ""])
        rows = [r for r in _options(parser) if not r.startswith(("| `--db`", "| `-v`"))]
        if rows:
            out.extend(["| option | what |", "|---|---|", *rows, ""])
        for name, sub, help_text in _subcommands(parser):
            walk(sub, f"{path} {name}", min(level + 1, 4), help_text)

    for name, sub, help_text in _subcommands(parser):
        walk(sub, f"dexstudio {name}", 2, help_text)
    return "\n".join(out) + "\n"


def rest_reference_markdown(schema: dict[str, Any] | None = None) -> str:
    """Markdown: the REST operations by tag, each with its method, path, summary, parameters
    and description (the same text as the OpenAPI docs at /docs)."""
    if schema is None:
        import tempfile
        from pathlib import Path

        from backend.api.app import create_app
        from backend.core.config import Settings

        with tempfile.TemporaryDirectory() as folder:
            schema = create_app(Settings(db=Path(folder) / "schema.sqlite", workers=0)).openapi()
    by_tag: dict[str, list[str]] = {}
    for path, operations in schema["paths"].items():
        for method, op in operations.items():
            lines = [f"### `{method.upper()} {path}`", "", f"**{op.get('summary', '')}**", ""]
            if op.get("description"):
                lines += [re.sub(r"\n\s*\n", "\n\n", op["description"]).strip(), ""]
            params = op.get("parameters", [])
            if params:
                lines += ["| parameter | in | what |", "|---|---|---|"]
                for p in params:
                    text = (p.get("description") or p.get("schema", {}).get("description") or "")
                    lines.append(f"| `{p['name']}` | {p['in']} | {text.replace('|', '/')} |")
                lines.append("")
            by_tag.setdefault((op.get("tags") or ["other"])[0], []).extend(lines)
    out = ["Generated from the server's OpenAPI schema at build time; a running server shows "
           "the same interactively at `/docs` (schemas, examples, try it out) and serves the "
           "schema at `/openapi.json`. Authenticate with `Authorization: Bearer TOKEN`.", ""]
    for tag in sorted(by_tag):
        out += [f"## {tag}", "", *by_tag[tag]]
    return "\n".join(out) + "\n"
