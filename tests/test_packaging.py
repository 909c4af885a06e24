"""The dependency pins: every package pyproject.toml asks for (extras included) has an exact
pin in constraints.txt inside the range pyproject allows, and every pinned package the venv
has is at its pin, so what passed here is what a fresh clone installs."""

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
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = pyproject["project"]
    lines = list(project["dependencies"]) + list(pyproject["build-system"]["requires"])
    for extra in project["optional-dependencies"].values():
        lines.extend(extra)
    return [Requirement(line) for line in lines]


def test_every_dependency_is_pinned_inside_its_range():
    pins = _pins()
    problems = []
    for req in _requirements():
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req.name} (pyproject.toml) has no pin in constraints.txt")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(f"constraints.txt pins {req.name}=={pins[name]}, outside "
                            f"pyproject's {req.specifier}")
    assert not problems, "\n".join(problems)


def test_the_venv_has_the_pinned_versions():
    pins = _pins()
    installed = {canonicalize_name(d.metadata["Name"]): Version(d.version)
                 for d in metadata.distributions()}
    problems = []
    for name in (canonicalize_name(r.name) for r in _requirements()):
        if name not in installed:
            problems.append(f"{name} is not installed (make test installs every extra)")
    for name, pin in pins.items():
        # the local label (+cpu on the torch build on disk) is not part of the pin
        if name in installed and Version(installed[name].public) != pin:
            problems.append(f"{name} {installed[name]} is installed, constraints.txt pins {pin}")
    assert not problems, "\n".join(problems) + (
        "\nafter an intended upgrade: `make constraints`; to go back to the pins: "
        "`make clean-venv test`")
