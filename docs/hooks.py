"""mkdocs hooks: the CLI and REST reference pages are generated from the product at build time
(backend/commands/reference.py), so they cannot go stale."""

from __future__ import annotations

from typing import Any

MARKERS = {"reference/cli.md": ("<!-- generated: cli -->", "cli_reference_markdown"),
           "reference/rest.md": ("<!-- generated: rest -->", "rest_reference_markdown")}


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    entry = MARKERS.get(page.file.src_uri)
    if entry is None:
        return markdown
    from backend.cli import build_parser
    from backend.commands import reference

    marker, function = entry
    text = (reference.cli_reference_markdown(build_parser()) if function == "cli_reference_markdown"
            else reference.rest_reference_markdown())
    return markdown.replace(marker, text)
