"""Installs outside the checkout: the wheel carries the whole product (pages, studio, npm
assets), a `dexstudio serve` from a fresh venv in another folder serves every page from it, and
the Dockerfile's steps only use files that exist and install that same wheel.

The fresh venv gets the project's dependencies through a .pth line pointing at this venv's
site-packages (installing them again would cost minutes and prove nothing about our wheel);
DexStudio itself comes only from the wheel: the editable hook of this checkout is not loaded
there, and the test checks where `backend` and `dexstudio_frontend` are imported from.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import site
import subprocess
import sys
import tomllib
from pathlib import Path

import httpx
import pytest

from tests.helpers.server import REPO, free_port, wait_for

pytestmark = pytest.mark.server


def _packages_on_disk() -> set[str]:
    found = set()
    for root in ("backend", "workers"):
        for init in (REPO / root).rglob("__init__.py"):
            found.add(".".join(init.parent.relative_to(REPO).parts))
    return found | {"dexstudio_frontend"}


def test_the_package_list_matches_the_folders():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    assert listed == _packages_on_disk(), (
        "pyproject.toml [tool.setuptools] packages must list every package folder: "
        f"missing {sorted(_packages_on_disk() - listed)}, extra {sorted(listed - _packages_on_disk())}")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A venv outside the checkout with DexStudio installed from a freshly built wheel."""
    if not (REPO / "frontend" / "node_modules" / "@mediapipe" / "hands" / "hands.js").is_file():
        pytest.fail("frontend/node_modules is missing: run `make test` (it runs npm ci first)")
    tmp = tmp_path_factory.mktemp("wheel")
    # Built from a copy: setuptools leaves a build/ folder beside the sources, whose stale
    # files would go into later wheels.
    source = tmp / "src"
    shutil.copytree(REPO, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", ".stamps", "demos_db", "build", "dist", "__pycache__", "*.egg-info",
        "test-artifacts", "runs"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--quiet", "-w", str(tmp / "dist"), str(source)], check=True, timeout=300,
                   capture_output=True)
    [wheel] = (tmp / "dist").glob("dexstudio-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    purelib = subprocess.run([str(venv / "bin" / "python"), "-c",
                              "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    Path(purelib, "_dexstudio_test_deps.pth").write_text(
        "\n".join(site.getsitepackages()) + "\n")
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps",
                    "--no-index", "--quiet", str(wheel)], check=True, timeout=300,
                   capture_output=True)
    return {"venv": venv, "wheel": wheel, "tmp": tmp, "purelib": Path(purelib)}


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "DEXSTUDIO_FRONTEND") and not k.startswith("DEXSTUDIO_")}
    return {**env, **extra}


def test_the_wheel_holds_the_product_and_imports_from_site_packages(installed):
    import zipfile

    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    for path in ("dexstudio_frontend/dashboard/overview.html", "dexstudio_frontend/static/api.js",
                 "dexstudio_frontend/studio/studio.js",
                 "dexstudio_frontend/node_modules/@mediapipe/hands/hands.js",
                 "dexstudio_frontend/node_modules/swagger-ui-dist/swagger-ui-bundle.js",
                 "backend/api/app.py", "workers/worker.py"):
        assert path in names, f"{path} is not in {installed['wheel'].name}"
    where = subprocess.run(
        [str(installed["venv"] / "bin" / "python"), "-c",
         "import json, backend, workers, dexstudio_frontend;"
         "from backend.core.config import frontend_dir;"
         "print(json.dumps([backend.__file__, workers.__file__, str(frontend_dir())]))"],
        cwd=installed["tmp"], env=_clean_env(), check=True, capture_output=True, text=True)
    for path in json.loads(where.stdout):
        assert Path(path).resolve().is_relative_to(installed["purelib"].resolve()), (
            f"{path} is not inside the fresh venv's site-packages")


def test_serve_from_the_wheel_loads_every_page(installed):
    tmp, port = installed["tmp"], free_port()
    log_path = tmp / "serve.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [str(installed["venv"] / "bin" / "dexstudio"), "serve", "--db", str(tmp / "db.sqlite"),
             "--port", str(port), "--workers", "0"],
            cwd=tmp, env=_clean_env(), stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        def ready():
            if proc.poll() is not None:
                raise AssertionError(f"serve exited: {log_path.read_text()[-3000:]}")
            try:
                return httpx.get(url + "/api/health", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, timeout=120, what="the wheel's server")
        token = re.search(r"login\?token=(\S+)", log_path.read_text()).group(1)
        with httpx.Client(base_url=url, timeout=30) as client:
            login = client.get("/login", params={"token": token})  # sets the session cookie
            assert login.status_code == 303, login.text
            problems = []
            for path, needle in [
                    ("/", b"Overview"), ("/demos", b"<html"), ("/runs", b"<html"),
                    ("/compare", b"<html"), ("/studio", b"studio.js"),
                    ("/static/app.css", b"{"), ("/static/api.js", b"Dex"),
                    ("/studio/studio.js", b"function"),
                    ("/static/mediapipe/hands.js", b"function"),
                    ("/static/mediapipe/hands_solution_simd_wasm_bin.wasm", b"\0asm"),
                    ("/static/swagger/swagger-ui-bundle.js", b"SwaggerUI"),
                    ("/docs", b"swagger-ui-bundle.js"), ("/static/vendor/plotly.min.js", b"plotly"),
                    ("/viser/", b"<html")]:
                response = client.get(path)
                if response.status_code != 200 or needle not in response.content:
                    problems.append(f"GET {path}: {response.status_code}, "
                                    f"{len(response.content)} bytes, {needle!r} not found")
            assert not problems, "\n".join(problems)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)


# ---------------------------------------------------------------------------- Dockerfile
def _instructions() -> list[tuple[str, str]]:
    text = (REPO / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            keyword, _, rest = line.partition(" ")
            out.append((keyword.upper(), rest.strip()))
    return out


def _ignored(path: str) -> bool:
    import fnmatch

    rules = [r.strip() for r in (REPO / ".dockerignore").read_text().splitlines()
             if r.strip() and not r.startswith("#")]
    ignored = False
    for rule in rules:  # last match wins, "!" re-includes (Docker's rule)
        negate = rule.startswith("!")
        pattern = rule[1:] if negate else rule
        if fnmatch.fnmatch(path, pattern) or fnmatch.fnmatch(path, pattern.replace("**/", "")):
            ignored = not negate
    return ignored


def test_the_dockerfile_copies_only_what_exists_and_installs_the_wheel():
    steps = _instructions()
    tracked = set(subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                                 check=True).stdout.splitlines())
    problems = []
    for keyword, rest in steps:
        if keyword != "COPY":
            continue
        *sources, _destination = shlex.split(rest)
        for source in sources:
            if not any(f == source or f.startswith(source.rstrip("/") + "/") for f in tracked):
                problems.append(f"COPY {source}: no tracked file there (a fresh clone lacks it)")
            elif _ignored(source):
                problems.append(f"COPY {source}: excluded by .dockerignore")
    runs = [rest for keyword, rest in steps if keyword == "RUN"]
    installs = [r for r in runs if re.search(r"pip install .*\"\.\[", r)]
    assert len(installs) == 1, f"expected one pip install of the project, got {installs}"
    assert " -e " not in installs[0], "the image must install the wheel, not an editable checkout"
    order = [(k, r) for k, r in steps]
    npm = next(i for i, (k, r) in enumerate(order) if k == "RUN" and "npm ci" in r)
    pip = next(i for i, (k, r) in enumerate(order) if k == "RUN" and r == installs[0])
    frontend = next(i for i, (k, r) in enumerate(order) if k == "COPY" and r.startswith("frontend "))
    assert npm < pip and frontend < pip, "npm ci and the frontend must precede the wheel build"
    workdirs = [r for k, r in steps if k == "WORKDIR"]
    assert workdirs[-1] != "/src", "the image should run outside its source folder"
    torch = [r for r in runs if "torch==" in r]
    assert torch and "torch==2.13.0" in torch[0], "the image pins the same torch as pyproject"
    assert not problems, "\n".join(problems)
