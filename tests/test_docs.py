"""The docs site: it builds with --strict (a broken link or anchor fails), its CLI and REST
references hold every command and operation of the code as it is, the README stays a page
of links, and `dexstudio serve` shows the built site at /guide (with a token, offline)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import build_parser
from backend.commands.reference import _subcommands
from backend.core.config import Settings
from backend.store import Store
from tests.helpers.server import REPO

MKDOCS = str(Path(sys.executable).parent / "mkdocs")


def build(config: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([MKDOCS, "build", "--strict", "--config-file", str(config),
                           "--site-dir", str(site)], capture_output=True, text=True,
                          timeout=300, cwd=config.parent)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    proc = build(REPO / "mkdocs.yml", out)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def test_the_references_hold_every_command_and_operation(site):
    cli = (site / "reference" / "cli.html").read_text()
    for name, sub, _ in _subcommands(build_parser()):
        assert f"dexstudio {name}" in cli, name
        for child, _, _ in _subcommands(sub):
            assert f"dexstudio {name} {child}" in cli, (name, child)
    rest = (site / "reference" / "rest.html").read_text()
    app = create_app(Settings(db=site.parent / "ref.sqlite", workers=0))
    for path, operations in app.openapi()["paths"].items():
        for method in operations:
            assert f"{method.upper()} {path}" in rest, (method, path)


def test_a_broken_link_fails_the_build(tmp_path):
    docs = tmp_path / "docs"
    shutil.copytree(REPO / "docs", docs)
    (docs / "results.md").write_text((docs / "results.md").read_text()
                                     + "\n[gone](no-such-page.md#nowhere)\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text((REPO / "mkdocs.yml").read_text())
    proc = build(config, tmp_path / "site")
    assert proc.returncode != 0 and "no-such-page.md" in proc.stdout + proc.stderr


def test_the_readme_is_short_and_links_into_the_docs():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 200
    for target in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (REPO / target).is_file(), target


def test_serve_shows_the_built_guide_with_a_token(site, tmp_path, monkeypatch):
    monkeypatch.setenv("DEXSTUDIO_DOCS_SITE", str(site))
    db = tmp_path / "g.sqlite"
    token = Store.open(db).tokens.create("reader", "demonstrator")[0]
    with TestClient(create_app(Settings(db=db, auth=True, workers=0))) as client:
        assert client.get("/guide/index.html", follow_redirects=False).status_code in (302, 303, 307)
        client.headers["Authorization"] = f"Bearer {token}"
        page = client.get("/guide/guide/researchers.html")
        assert page.status_code == 200 and "Guide for researchers" in page.text
        assert "default-src 'self'" in page.headers["content-security-policy"]
        # Offline: no stylesheet, script, image or font from another host.
        assert not re.search(r'src="https?://|<link[^>]*href="https?://|@import', page.text)
        assert client.get("/guide/search/search_index.json").status_code == 200
        for bad in ("../../etc/passwd", "%2e%2e/%2e%2e/etc/passwd", "hooks.py"):
            assert client.get(f"/guide/{bad}").status_code == 404, bad
