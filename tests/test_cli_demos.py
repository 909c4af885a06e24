"""The `dexstudio demos` commands through the real console script."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.server  # CLI, server and worker subprocesses


def dexstudio(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "backend.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"dexstudio {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def last_json(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_import_list_export_replay_door(tmp_path, door_demos_path):
    db = str(tmp_path / "cli.sqlite")
    out = last_json(dexstudio("demos", "import", str(door_demos_path), "--task", "door",
                              "--demonstrator", "dapg-human", "--db", db))
    assert out["ids"] == list(range(1, 26))
    listing = dexstudio("demos", "list", "--task", "door", "--db", db).stdout
    assert "25 demo(s)" in listing
    exported = tmp_path / "door.pickle"
    assert last_json(dexstudio("demos", "export", "--task", "door", "--format", "dapg",
                               "-o", str(exported), "--db", db))["demos"] == 25
    with exported.open("rb") as f:
        paths = pickle.load(f)  # our own export: trusted here
    with door_demos_path.open("rb") as f:
        original = pickle.load(f)
    for a, b in zip(paths, original, strict=True):
        np.testing.assert_array_equal(a["actions"], b["actions"])
    replay = dexstudio("demos", "replay", "--task", "door", "--db", db)
    result = last_json(replay)
    assert result == {"task": "door", "demos": 25, "successes": 6}
    # The replay succeeds on the same demos that the recorded data says succeeded.
    recorded = {i + 1 for i, p in enumerate(original) if (p["observations"][:, 28] >= 1.35).sum() > 25}
    replayed = {int(line.split()[1].rstrip(":")) for line in replay.stdout.splitlines()
                if line.endswith("(success)")}
    assert replayed == recorded and len(recorded) == 6


def test_replay_save_stores_the_simulated_episodes(tmp_path, door_demos_path):
    from backend.sim import tasks
    from backend.sim.env import Simulation
    from backend.store import Store

    db = str(tmp_path / "cli.sqlite")
    dexstudio("demos", "import", str(door_demos_path), "--task", "door",
              "--demonstrator", "dapg-human", "--db", db)
    refused = dexstudio("demos", "replay", "--task", "door", "--tag", "resim", "--db", db,
                        check=False)
    assert refused.returncode == 2 and "--save" in refused.stderr
    bad_tag = dexstudio("demos", "replay", "--task", "door", "--save", "--tag", "a,b", "--db", db,
                        check=False)
    assert bad_tag.returncode == 2 and "a,b" in bad_tag.stderr
    store = Store.open(db)
    assert store.demos.count(task="door") == 25  # the refused calls stored nothing
    store.close()

    out = last_json(dexstudio("demos", "replay", "--task", "door", "--demos", "ids:1,2,3",
                              "--save", "--tag", " resim", "--db", db))
    assert out["demos"] == 3 and out["saved_ids"] == [26, 27, 28]
    again = dexstudio("demos", "replay", "--task", "door", "--demos", "ids:3,26", "--save",
                      "--db", db)
    assert last_json(again)["saved_ids"] == [29]  # demo 26 is a replay: not copied again
    assert "demo 26: a replay itself" in again.stderr
    task = tasks.load("door")
    sim = Simulation(task)
    store = Store.open(db)
    assert store.demos.select("door", "source:replay") == [26, 27, 28, 29]
    assert store.demos.select("door", "tag:resim") == [26, 27, 28]
    for original_id, replay_id in zip([1, 2, 3], [26, 27, 28], strict=True):
        original, replayed = store.demos.load(original_id), store.demos.load(replay_id)
        record = store.demos.get(replay_id)
        assert record.demonstrator == "dapg-human" and record.extra == {"replay_of": original_id}
        assert record.tags == ["resim"]
        assert record.success == task.episode_success(replayed.goal_achieved)
        assert record.score == replayed.score and record.length == original.length
        np.testing.assert_array_equal(replayed.actions, original.actions)
        # The replay starts where an episode from that initial state starts; the recorded
        # human demo starts mid-motion (obs[2], the forearm roll ARRz = qpos[3], is already
        # 0.2-0.5 rad).
        np.testing.assert_array_equal(replayed.observations[0], sim.reset(original.init_state))
        assert abs(replayed.observations[0, 2] - original.observations[0, 2]) > 0.1
        sim.reset(original.init_state)
        first_step = sim.step(original.actions[0])[0]
        np.testing.assert_array_equal(replayed.observations[1], first_step)
    store.close()


@pytest.mark.parametrize("fmt", ["npz", "json"])
def test_export_formats_and_bad_input(tmp_path, door_demos_path, fmt):
    db = str(tmp_path / "cli.sqlite")
    dexstudio("demos", "import", str(door_demos_path), "--task", "door", "--db", db)
    target = tmp_path / f"out.{fmt}"
    dexstudio("demos", "export", "--task", "door", "--format", fmt, "--demos", "ids:1,2",
              "-o", str(target), "--db", db)
    again = last_json(dexstudio("demos", "import", str(target), "--task", "door", "--db", db))
    assert len(again["ids"]) == 2
    bad = dexstudio("demos", "import", str(door_demos_path), "--task", "relocate", "--db", db,
                    check=False)
    assert bad.returncode == 2 and "actions have 28 dims, the task has 30" in bad.stderr
    assert "nothing was imported" in bad.stderr
    missing = dexstudio("demos", "export", "--task", "door", "--format", fmt, "--demos", "ids:99",
                        "-o", str(target), "--db", db, check=False)
    assert missing.returncode == 2 and "99" in missing.stderr
