"""Shared fixtures: paths to the shared real data, temporary stores."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import pytest

# `import backend` picks MuJoCo's headless OpenGL back-end (MUJOCO_GL), which MuJoCo reads
# once, at its own import. A test module that imports mujoco before anything of ours (e.g.
# test_learn_maths.py, collected first when a subset is run) would otherwise bind rendering
# to GLFW, and the first video a worker renders in that process aborts the interpreter.
import backend  # noqa: F401

# The file order that balances `make test`'s two workers (heaviest first).
from tests.helpers.schedule import (  # noqa: F401
    pytest_addoption,
    pytest_collection_modifyitems,
    pytest_runtest_logreport,
    pytest_sessionfinish,
)

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DEXSTUDIO_SHARED", REPO.parent / "shared"))
DOOR_DEMOS = SHARED / "data" / "dapg" / "door-v0_demos.pickle"
POLICIES = SHARED / "data" / "dapg" / "policies"

warnings.filterwarnings("ignore", message=".*environment's reward functions were updated.*")

# A command run without --db (e.g. `dexstudio train`, which records its run) must never write
# into the developer's demos_db/: the suite's default database is a throw-away one.
_DEFAULT_DB_DIR = tempfile.mkdtemp(prefix="dexstudio-tests-")
os.environ["DEXSTUDIO_DB"] = str(Path(_DEFAULT_DB_DIR) / "default.sqlite")
atexit.register(shutil.rmtree, _DEFAULT_DB_DIR, ignore_errors=True)  # one per pytest process

# Every finished run's worker renders an evaluation video. In tests (in-process workers and
# the server/worker subprocesses, which inherit the environment) one small episode: ~1 s a
# run instead of ~6 s at the product's 2 episodes of 320x240 at 50 fps. Video tests set theirs.
os.environ.setdefault("DEXSTUDIO_RUN_VIDEO_EPISODES", "1")
os.environ.setdefault("DEXSTUDIO_VIDEO_SIZE", "64x48")
os.environ.setdefault("DEXSTUDIO_VIDEO_FPS", "25")


def require_shared(path: Path) -> Path:
    if not path.exists():  # CI has ../shared beside the checkout: missing data is a failure
        pytest.fail(f"shared data not found at {path} (set DEXSTUDIO_SHARED)")
    return path


@pytest.fixture
def door_demos_path() -> Path:
    return require_shared(DOOR_DEMOS)


@pytest.fixture
def store(tmp_path):
    from backend.store import Store

    s = Store.open(tmp_path / "test.sqlite")
    yield s
    s.close()


@pytest.fixture(scope="module")
def task():
    """The relocate task (tests of the retargeting path)."""
    from backend.sim.tasks import load

    return load("relocate")
