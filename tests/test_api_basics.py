"""The API app starts on a temporary database and serves health and the OpenAPI docs."""

from __future__ import annotations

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
