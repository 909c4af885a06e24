"""Datasets: versioned, immutable demo sets with a content hash, through the store, REST
(runs and experiments cite them, pinned to a version) and the CLI; bad references named,
demos a dataset holds cannot be deleted."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main as dexstudio
from backend.core.config import Settings
from backend.store import DemoInUse, DemoValidationError, NotFound, Store
from backend.store.formats import read_demos
from tests.helpers.data import door_database, role_tokens


@pytest.fixture
def store(tmp_path):
    store = door_database(tmp_path / "d.sqlite", keep=4)
    yield store
    store.close()


def test_versions_are_immutable_and_hashed_by_content(store, tmp_path):
    store.demos.update(1, tags=["good"])
    store.demos.update(2, tags=["good"])
    first = store.datasets.create("door-good", "door", "tag:good", description="takes 1, 2")
    assert (first.version, first.demo_ids, first.reference) == (1, [1, 2], "door-good@1")
    # Tagging another demo later changes the tag selection, not the dataset.
    store.demos.update(3, tags=["good"])
    assert store.demos.select("door", "tag:good") == [1, 2, 3]
    assert store.demos.select("door", "dataset:door-good@1") == [1, 2]
    second = store.datasets.create("door-good", "door", "tag:good")
    assert (second.version, second.demo_ids) == (2, [1, 2, 3])
    assert store.demos.select("door", "dataset:door-good") == [1, 2, 3]  # the latest
    assert store.datasets.pin("dataset:door-good+success") == "dataset:door-good@2+success"
    # The hash depends on the demos' content, not on when or under which name: the same ids
    # in another dataset hash alike; other ids do not.
    again = store.datasets.create("other-name", "door", "ids:1,2")
    assert again.content_hash == first.content_hash != second.content_hash
    # ... and the same demos imported into another database hash alike too.
    copy = door_database(tmp_path / "copy.sqlite", keep=4)
    assert copy.datasets.create("x", "door", "ids:1,2").content_hash == first.content_hash
    copy.close()


def test_bad_names_references_and_deletes_are_refused_naming_the_value(store):
    store.datasets.create("door-all", "door", "all")
    with pytest.raises(DemoValidationError, match="bad dataset name 'has space'"):
        store.datasets.create("has space", "door", "all")
    with pytest.raises(DemoValidationError, match="chooses no door demos"):
        store.datasets.create("empty", "door", "tag:nothing")
    with pytest.raises(NotFound, match="has no version 7; it has 1"):
        store.demos.select("door", "dataset:door-all@7")
    with pytest.raises(NotFound, match="'nope' does not exist"):
        store.demos.select("door", "dataset:nope")
    with pytest.raises(DemoValidationError, match="holds door demos, not relocate"):
        store.demos.select("relocate", "dataset:door-all")
    with pytest.raises(DemoValidationError, match="cannot hold relocate demos"):
        store.datasets.create("door-all", "relocate", "all")
    before = store.demos.count()
    with pytest.raises(DemoInUse, match=r"demo 2 is in dataset\(s\) door-all@1"):
        store.demos.delete(2)
    assert store.demos.count() == before and store.datasets.holding(2) == ["door-all@1"]


def test_rest_runs_cite_a_pinned_version_and_demos_in_use_are_409(store):
    tokens = role_tokens(store)
    settings = Settings(db=store.path, auth=True, workers=0)
    with TestClient(create_app(settings)) as client:
        client.headers["Authorization"] = f"Bearer {tokens['researcher']}"
        created = client.post("/api/datasets", json={"name": "door-two", "task": "door",
                                                     "demos": "ids:1,2", "description": "two"})
        assert created.status_code == 201, created.text
        body = created.json()
        assert (body["reference"], body["demos"], len(body["content_hash"])) == ("door-two@1", 2, 64)
        bad = client.post("/api/datasets", json={"name": "x", "task": "door", "demos": "tag:none"})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "demos"]
        assert client.get("/api/datasets/door-two").json()["version"] == 1
        assert client.get("/api/datasets/door-two/3").status_code == 404
        assert [d["reference"] for d in client.get("/api/datasets", params={"task": "door"}).json()] \
            == ["door-two@1"]
        download = client.get("/api/datasets/door-two/1/download", params={"format": "json"})
        assert download.status_code == 200
        parsed = read_demos(download.content, "json", "door")
        np.testing.assert_array_equal(parsed[1].trajectory.actions, store.demos.load(2).actions)
        # A run launched on the name trains on, and cites, the version that was latest.
        launched = client.post("/api/runs", json={"preset": "BC", "task": "door",
                                                  "demos": "dataset:door-two",
                                                  "config": {"epochs": 1}})
        assert launched.status_code == 201, launched.text
        run = launched.json()["runs"][0]
        assert run["demo_selector"] == "dataset:door-two@1" and run["demo_ids"] == [1, 2]
        client.post("/api/datasets", json={"name": "door-two", "task": "door", "demos": "ids:3"})
        assert client.get(f"/api/runs/{run['id']}").json()["demo_selector"] == "dataset:door-two@1"
        unknown = client.post("/api/runs", json={"preset": "BC", "task": "door",
                                                 "demos": "dataset:door-two@9"})
        assert unknown.status_code == 422 and "no version 9" in unknown.text
        # An experiment variant may name one too (the dry run resolves it).
        plan = client.post("/api/experiments", params={"dry_run": True}, json={
            "name": "on a dataset", "tasks": ["door"], "demos": "dataset:door-two@2",
            "iterations": 1, "variants": [{"name": "bc", "preset": "BC"}]})
        assert plan.status_code == 200, plan.text
        # Deleting a demo a dataset holds: 409 naming the dataset, nothing deleted.
        refused = client.delete("/api/demos/3", headers={"Authorization":
                                                         f"Bearer {tokens['admin']}"})
        assert refused.status_code == 409 and "door-two@2" in refused.text
        assert store.demos.get(3).id == 3
        client.post(f"/api/runs/{run['id']}/cancel")


def test_cli_create_show_export_and_train_on_a_dataset(store, tmp_path, capsys):
    db = str(store.path)

    def run(*argv):
        code = dexstudio([*argv, "--db", db])
        out = capsys.readouterr()
        return code, out.out.strip().splitlines(), out.err

    code, lines, _ = run("datasets", "create", "door-first", "--task", "door", "--demos", "ids:1,3")
    assert code == 0 and json.loads(lines[-1])["reference"] == "door-first@1"
    code, lines, _ = run("datasets", "show", "door-first@1")
    shown = json.loads(lines[-1])
    assert shown["demo_ids"] == [1, 3] and shown["selector"] == "ids:1,3"
    out = tmp_path / "first.npz"
    code, lines, _ = run("datasets", "export", "door-first", "--format", "npz", "-o", str(out))
    assert code == 0 and len(read_demos(out.read_bytes(), "npz", "door")) == 2
    code, _, err = run("datasets", "export", "door-first", "--format", "npz", "-o", str(out))
    assert code != 0 and "exists" in err  # an export never overwrites
    code, _, err = run("datasets", "show", "door-first@4")
    assert code != 0 and "no version 4" in err
    code, lines, err = run("train", "--algo", "bc", "--task", "door", "--demos", "dataset:door-first",
                           "--set", "epochs=1", "--out", str(tmp_path / "bc"))
    assert code == 0, err
    reopened = Store.open(store.path)
    cli_run = reopened.runs.list()[-1]
    assert cli_run.demo_selector == "dataset:door-first@1" and cli_run.demo_ids == [1, 3]
    reopened.close()
    code, _, err = run("demos", "delete", "1")
    assert code != 0 and "door-first@1" in err
