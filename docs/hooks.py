"""mkdocs hooks: the CLI and REST reference pages are generated from the product at build time
(backend/commands/reference.py), so they cannot go stale."""

from __future__ import annotations

from typing import Any


def _cli() -> str:
    from backend.cli import build_parser
    from backend.commands.reference import cli_reference_markdown

    return cli_reference_markdown(build_parser())


def _rest() -> str:
    from backend.commands.reference import rest_reference_markdown

    return rest_reference_markdown()


#: page → (the placeholder in it, what replaces it)
MARKERS = {"reference/cli.md": ("<!-- generated: cli -->", _cli),
           "reference/rest.md": ("<!-- generated: rest -->", _rest)}


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    entry = MARKERS.get(page.file.src_uri)
    if entry is None:
        return markdown
    marker, generate = entry
    return markdown.replace(marker, generate())
