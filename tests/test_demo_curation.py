"""Trimming a demo into a new one (the original immutable, the lineage kept), a cut head
that replays from its rebuilt initial state, success labels and ratings with their history,
through the store, REST and the CLI; bad cuts named."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main as dexstudio
from backend.core.config import Settings
from backend.learn.networks import GaussianMLPPolicy
from backend.sim import tasks
from backend.sim.env import Simulation
from backend.sim.replay import replay
from backend.sim.sampler import SerialSampler
from backend.store import DemoMeta, DemoValidationError
from tests.helpers.data import door_database, role_tokens


@pytest.fixture
def store(tmp_path):
    store = door_database(tmp_path / "c.sqlite", keep=2)  # DAPG pickles: no qpos/qvel
    task = tasks.load("relocate")
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=3)
    (traj,) = SerialSampler(task).sample(policy.snapshot(), 1, seed=11, record_state=True)
    store.demos.add(traj, DemoMeta(task="relocate", source="synthetic", demonstrator="c",
                                   tags=["keep"]))
    yield store
    store.close()


def test_a_cut_head_replays_from_its_rebuilt_initial_state(store):
    original = store.demos.load(3)
    new_id = store.demos.trim(3, 60, 180, who="tester")
    piece = store.demos.load(new_id)
    assert piece.length == 120 and store.demos.get(new_id).tags == ["keep"]
    np.testing.assert_array_equal(piece.actions, original.actions[60:180])
    assert store.demos.get(new_id).extra["trimmed_from"] == {"demo_id": 3, "start": 60, "stop": 180}
    # Re-simulated from the rebuilt state with its own actions, it follows the recording.
    task = tasks.load("relocate")
    again = replay(task, piece, Simulation(task))
    assert np.abs(again.observations - piece.observations).max() < 0.01
    # The original is as it was; both histories name the cut.
    np.testing.assert_array_equal(store.demos.load(3).actions, original.actions)
    assert store.demos.history(3)[-1]["change"] == {"trimmed_to": new_id, "start": 60, "stop": 180}
    assert store.demos.history(new_id)[-1]["who"] == "tester"


def test_bad_cuts_are_named_and_store_nothing(store):
    before = store.demos.count()
    for start, stop, text in ((0, 500, "<= 200"), (50, 40, "[50, 40)"), (0, 200, "nothing to cut")):
        with pytest.raises(DemoValidationError, match=text.replace("[", r"\[").replace(")", r"\)")):
            store.demos.trim(3, start, stop)
    with pytest.raises(DemoValidationError, match="head cannot be cut: only its tail"):
        store.demos.trim(1, 10, 100)  # the human door demo has no recorded qpos/qvel
    assert store.demos.count() == before
    tail = store.demos.trim(1, 0, 100)  # its tail can
    assert store.demos.load(tail).length == 100


def test_labels_and_ratings_through_rest_and_the_cli(store, capsys):
    tokens = role_tokens(store)
    with TestClient(create_app(Settings(db=store.path, auth=True, workers=0))) as client:
        client.headers["Authorization"] = f"Bearer {tokens['researcher']}"
        changed = client.patch("/api/demos/3", json={"success": True, "rating": 4})
        assert changed.status_code == 200
        assert (changed.json()["success"], changed.json()["rating"]) == (True, 4)
        assert client.patch("/api/demos/3", json={"rating": 9}).status_code == 422
        history = client.get("/api/demos/3/history").json()
        assert history[-1]["who"] == "t-researcher"
        assert history[-1]["change"]["rating"] == [None, 4]
        cut = client.post("/api/demos/3/trim", json={"start": 0, "stop": 150})
        assert cut.status_code == 201 and cut.json()["length"] == 150
        bad = client.post("/api/demos/3/trim", json={"start": 10, "stop": 5})
        assert bad.status_code == 422 and "[10, 5)" in bad.text
    db = str(store.path)
    assert dexstudio(["demos", "label", "3", "--rating", "2", "--db", db]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rating"] == 2
    assert dexstudio(["demos", "trim", "3", "--start", "20", "--stop", "90", "--db", db]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["length"] == 70
    assert dexstudio(["demos", "trim", "3", "--start", "20", "--stop", "900", "--db", db]) != 0
    assert "<= 200" in capsys.readouterr().err
