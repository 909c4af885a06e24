"""Headless Chromium for browser tests and benchmarks: Debian's build, the flags this machine
needs (no sandbox as root, no GPU, no background networking), and a server with a token."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.helpers.server import REPO, Server, make_token

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
ARTIFACTS = REPO / "test-artifacts"
#: For screenshots, not Playwright's 30 s default: a screenshot waits for the next composited
#: frame, and with MediaPipe and software WebGL on a loaded 2-core machine one took longer.
SCREENSHOT_TIMEOUT_MS = 180_000


def require_chromium() -> None:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM} (make test installs it)")


def server_with_token(db: Path, role: str, name: str, workers: int = 0,
                      extra_env: dict[str, str] | None = None) -> tuple[Server, str]:
    """A `dexstudio serve` on `db` (ready) and a fresh token of `role` on it."""
    token = make_token(db, role=role, name=name)
    return Server(db, workers=workers, extra_env=extra_env).wait_ready(), token


@contextmanager
def guarded_page(browser, *, name: str, viewport: dict | None = None,
                 expected_failures: tuple[str, ...] = (), **context_options):
    """A new context's page in which every request that does not go to 127.0.0.1 is aborted
    and a page error or console error (outside URLs containing one of `expected_failures`,
    or of `tab.expected_failures`, which a test may extend with what it provokes) fails the
    test on exit; a full-page screenshot goes to test-artifacts/{name}.png."""
    context = browser.new_context(viewport=viewport or {"width": 1300, "height": 1000},
                                  **context_options)
    blocked: list[str] = []
    errors: list[str] = []

    def route(r):
        if r.request.url.startswith("http://127.0.0.1:"):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    def console(msg):
        url = (msg.location or {}).get("url", "")
        if msg.type == "error" and not any(part in url for part in tab.expected_failures):
            errors.append(f"{msg.text} ({url})")

    context.route("**/*", route)
    tab = context.new_page()
    tab.expected_failures = list(expected_failures)
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    tab.on("console", console)
    try:
        yield tab
        ARTIFACTS.mkdir(exist_ok=True)
        tab.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True,
                       timeout=SCREENSHOT_TIMEOUT_MS)
    finally:
        context.close()
    assert not blocked, f"requests outside 127.0.0.1: {blocked}"
    assert not errors, f"errors in the page: {errors}"
