"""Headless Chromium for browser tests and benchmarks: Debian's build, the flags this machine
needs (no sandbox as root, no GPU, no background networking), and a server with a token."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.server import REPO, Server, make_token

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
ARTIFACTS = REPO / "test-artifacts"


def require_chromium() -> None:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM} (make test installs it)")


def server_with_token(db: Path, role: str, name: str, workers: int = 0) -> tuple[Server, str]:
    """A `dexstudio serve` on `db` (ready) and a fresh token of `role` on it."""
    token = make_token(db, role=role, name=name)
    return Server(db, workers=workers).wait_ready(), token
