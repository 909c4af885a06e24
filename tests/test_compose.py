"""docker-compose.yml is valid against the compose specification and has the services the
deployment needs (no Docker engine here: validation only)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def test_compose_file_validates_against_the_spec():
    exe = shutil.which("check-jsonschema") or str(Path(sys.executable).parent / "check-jsonschema")
    proc = subprocess.run([exe, "--builtin-schema", "vendor.compose-spec",
                           str(REPO / "docker-compose.yml")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_compose_services_and_profiles():
    spec = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = spec["services"]
    assert {"api", "worker", "ray-head", "ray-worker", "worker-ray"} <= set(services)
    for name in ("api", "worker"):
        assert "profiles" not in services[name]
        assert "demos_db:/data" in services[name]["volumes"]
    for name in ("ray-head", "ray-worker", "worker-ray"):
        assert services[name]["profiles"] == ["ray"]
    assert "ray-head:6379" in " ".join(services["worker-ray"]["command"])
    assert services["api"]["ports"] == ["127.0.0.1:8000:8000"]
    assert (REPO / "Dockerfile").is_file()
