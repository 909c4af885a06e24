"""The API app starts on a temporary database and serves health and the OpenAPI docs."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings


def test_health_and_docs(tmp_path):
    app = create_app(Settings(db=tmp_path / "api.sqlite", auth=False))
    with TestClient(app) as client:
        health = client.get("/api/health")
        assert health.status_code == 200 and health.json()["status"] == "ok"
        assert client.get("/docs").status_code == 200
        spec = client.get("/openapi.json").json()
        assert spec["info"]["title"] == "DexStudio"
        assert "/api/health" in spec["paths"]


def test_openapi_declares_the_bearer_scheme_for_swaggers_authorize(tmp_path):
    """Swagger UI shows Authorize only for a declared scheme; every operation but the health
    check needs the token."""
    app = create_app(Settings(db=tmp_path / "api.sqlite", auth=False))
    with TestClient(app) as client:
        spec = client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer",
        "description": "an API token: `dexstudio tokens create --role ROLE --name NAME`"}
    assert spec["security"] == [{"bearer": []}]
    assert spec["paths"]["/api/health"]["get"]["security"] == []
    assert "security" not in spec["paths"]["/api/runs"]["get"]  # the global requirement


def test_cli_version_and_global_options_before_the_command(tmp_path, capsys):
    from backend.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.startswith("dexstudio ")
    db = tmp_path / "before.sqlite"
    assert main(["--db", str(db), "tokens", "list"]) == 0 and db.exists()
    after = tmp_path / "after.sqlite"
    assert main(["-v", "tokens", "list", "--db", str(after)]) == 0 and after.exists()
