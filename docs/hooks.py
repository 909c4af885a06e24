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
    from backend.commands import reference

    marker, function = entry
    return markdown.replace(marker, getattr(reference, function)())
