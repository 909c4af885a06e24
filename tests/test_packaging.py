"""The dependency pins: every package pyproject.toml asks for (extras included) has an exact
pin in constraints.txt inside the range pyproject allows, and the venv the suite runs in has
exactly that version, so what passed here is what a fresh clone installs."""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]


def _pins() -> dict[str, Version]:
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep, f"constraints.txt line {line!r} is not an exact pin (name==version)"
        pins[canonicalize_name(name)] = Version(version)
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        lines.extend(extra)
    return [Requirement(line) for line in lines]


def test_every_dependency_is_pinned_inside_its_range():
    pins = _pins()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} (pyproject.toml) has no pin in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt pins {req.name}=={pins[name]}, outside pyproject's {req.specifier}")


def test_the_venv_has_the_pinned_versions():
    pins = _pins()
    for req in _requirements():
        name = canonicalize_name(req.name)
        installed = Version(metadata.version(req.name))
        # the local label (+cpu on the torch build on disk) is not part of the pin
        assert Version(installed.public) == pins[name], (
            f"{req.name} {installed} is installed but constraints.txt pins {pins[name]}: "
            "reinstall with `make test`, or refresh the pins with `make constraints`")
