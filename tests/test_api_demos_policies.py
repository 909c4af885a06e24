"""REST API for demos and policies through FastAPI's TestClient, auth on, real tokens.

One temporary database holds the 25 public DAPG door demos and one finished tiny BC run
(executed in-process by a real `Worker`, so its policies are real artifacts). Every demos and
policies route is exercised: list/filter/sort/page, metadata, series, downloads and exports
that load back into identical arrays, all-or-nothing import, patch (bearer and cookie with
CSRF), delete, policy listing and every download format (state dict, TorchScript, ONNX run in
onnxruntime, torch.export).
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import numpy as np
import onnxruntime
import pytest
import torch
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings
from backend.store import Store
from backend.store.formats import read_demos, safe_loads
from backend.store.transfer import import_demos

ARRAYS = ("observations", "actions", "rewards", "goal_achieved")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """(client, tokens, store, run_id) on a database with door demos and one finished BC run."""
    from tests.helpers.data import door_database, role_tokens
    from tests.helpers.runs import finished_bc_run

    db = tmp_path_factory.mktemp("api") / "api.sqlite"
    settings = Settings(db=db, auth=True, workers=0)
    store = door_database(db, demonstrator="dapg-human", tags=("dapg",))
    tokens = role_tokens(store)
    run_id = finished_bc_run(store, settings, demos="ids:1,2,3", epochs=2)
    with TestClient(create_app(settings)) as client:
        yield client, tokens, store, run_id
    store.close()


def auth(tokens, role="researcher"):
    return {"Authorization": f"Bearer {tokens[role]}"}


def same_trajectory(a, b) -> None:
    for name in ARRAYS:
        left, right = getattr(a, name), getattr(b, name)
        if left is None or right is None:
            assert left is None and right is None, name
            continue
        np.testing.assert_array_equal(left, right, err_msg=name)
    assert sorted(a.init_state) == sorted(b.init_state)
    for key in a.init_state:
        np.testing.assert_array_equal(a.init_state[key], b.init_state[key], err_msg=key)


# ====================================================================== listing
def test_list_filters_sorting_and_pagination(env):
    client, tokens, store, _ = env
    assert client.get("/api/demos").status_code == 401
    page = client.get("/api/demos", headers=auth(tokens, "demonstrator")).json()
    assert page["total"] == 25 and len(page["demos"]) == 25 and page["limit"] == 100

    seen = []
    for offset in range(0, 25, 10):
        chunk = client.get("/api/demos", headers=auth(tokens),
                           params={"limit": 10, "offset": offset}).json()
        assert chunk["total"] == 25
        seen += [d["id"] for d in chunk["demos"]]
    assert seen == sorted(seen) and len(set(seen)) == 25

    def total(**params):
        response = client.get("/api/demos", headers=auth(tokens), params=params)
        assert response.status_code == 200, response.text
        return response.json()

    successes = [r.id for r in store.demos.list(task="door") if r.success]
    assert 0 < len(successes) < 25
    ok = total(task="door", success="true")
    assert ok["total"] == len(successes) and all(d["success"] for d in ok["demos"])
    assert total(success="false")["total"] == 25 - len(successes)
    assert total(task="relocate")["total"] == 0
    assert total(source="import", demonstrator="dapg-human", tag="dapg", pso="false")["total"] == 25
    assert total(tag="nope")["total"] == 0
    assert total(created_after="2999-01-01")["total"] == 0
    assert total(created_before="2999-01-01", created_after="2000-01-01")["total"] == 25

    longest = total(order_by="length", descending="true")["demos"]
    lengths = [d["length"] for d in longest]
    assert lengths == sorted(lengths, reverse=True)
    bad = client.get("/api/demos", headers=auth(tokens), params={"order_by": "arrays"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "order_by"]
    assert client.get("/api/demos", headers=auth(tokens), params={"limit": 0}).status_code == 422


def test_metadata_summary_and_series(env):
    client, tokens, store, _ = env
    demo = client.get("/api/demos/5", headers=auth(tokens, "demonstrator")).json()
    record = store.demos.get(5)
    assert demo["id"] == 5 and demo["task"] == "door" and demo["length"] == record.length
    assert demo["obs_dim"] == 39 and demo["act_dim"] == 28 and demo["tags"] == ["dapg"]
    missing = client.get("/api/demos/9999", headers=auth(tokens))
    assert missing.status_code == 404 and "9999" in missing.json()["detail"]

    summary = client.get("/api/demos/summary", headers=auth(tokens)).json()
    assert summary["total"] == 25
    (row,) = summary["rows"]
    assert (row["task"], row["source"], row["demos"]) == ("door", "import", 25)

    series = client.get("/api/demos/5/series", headers=auth(tokens)).json()["series"]
    traj = store.demos.load(5)
    assert series["step"] == list(range(traj.length))
    np.testing.assert_allclose(series["reward"], traj.rewards)
    np.testing.assert_allclose(series["door_hinge"], traj.observations[:, 28])
    assert series["goal_achieved"] == traj.goal_achieved.astype(int).tolist()


# ====================================================================== downloads
@pytest.mark.parametrize("fmt", ["dapg", "npz", "json"])
def test_download_loads_back_into_identical_arrays(env, fmt):
    client, tokens, store, _ = env
    assert client.get("/api/demos/7/download", headers=auth(tokens, "demonstrator"),
                      params={"format": fmt}).status_code == 403
    response = client.get("/api/demos/7/download", headers=auth(tokens), params={"format": fmt})
    assert response.status_code == 200
    extension = {"dapg": "pickle", "npz": "npz", "json": "json"}[fmt]
    assert f'filename="door-demo-7.{extension}"' in response.headers["content-disposition"]
    stored = store.demos.load(7)
    (parsed,) = read_demos(response.content, fmt, "door")
    if fmt == "dapg":  # the DAPG format carries the four standard keys only
        for name in ("observations", "actions", "rewards"):
            np.testing.assert_array_equal(getattr(parsed.trajectory, name), getattr(stored, name))
    else:
        same_trajectory(parsed.trajectory, stored)
        assert parsed.meta["id"] == 7 and parsed.meta["demonstrator"] == "dapg-human"
    if fmt == "npz":  # plain numpy, no pickles inside
        archive = np.load(io.BytesIO(response.content), allow_pickle=False)
        np.testing.assert_array_equal(archive["demo0/observations"], stored.observations)
        np.testing.assert_array_equal(archive["demo0/actions"], stored.actions)
        assert json.loads(str(archive["meta"]))[0]["task"] == "door"
    if fmt == "json":
        body = json.loads(response.content)
        np.testing.assert_array_equal(np.array(body["demos"][0]["arrays"]["actions"]), stored.actions)
    if fmt == "dapg":
        paths = safe_loads(response.content)  # plain lists of numpy arrays only
        np.testing.assert_array_equal(paths[0]["init_state_dict"]["qpos"], stored.init_state["qpos"])


@pytest.mark.parametrize("fmt", ["dapg", "npz", "json"])
def test_export_many(env, fmt):
    client, tokens, store, _ = env
    response = client.get("/api/demos/export", headers=auth(tokens),
                          params={"task": "door", "ids": "3,1,2", "format": fmt})
    assert response.status_code == 200, response.text
    parsed = read_demos(response.content, fmt, "door")
    assert len(parsed) == 3
    for demo, demo_id in zip(parsed, (1, 2, 3), strict=True):  # id order, whatever the query order
        np.testing.assert_array_equal(demo.trajectory.observations, store.demos.load(demo_id).observations)
        np.testing.assert_array_equal(demo.trajectory.actions, store.demos.load(demo_id).actions)

    everything = client.get("/api/demos/export", headers=auth(tokens),
                            params={"task": "door", "format": fmt})
    assert len(read_demos(everything.content, fmt, "door")) == 25
    successful = client.get("/api/demos/export", headers=auth(tokens),
                            params={"task": "door", "demos": "success", "format": fmt})
    assert len(read_demos(successful.content, fmt, "door")) == store.demos.count(task="door", success=True)


def test_export_errors(env):
    client, tokens, _, _ = env
    missing = client.get("/api/demos/export", headers=auth(tokens), params={"task": "door", "ids": "1,999"})
    assert missing.status_code == 422 and missing.json()["detail"][0]["loc"] == ["query", "ids"]
    assert client.get("/api/demos/export", headers=auth(tokens),
                      params={"task": "door", "ids": "x"}).status_code == 422
    none = client.get("/api/demos/export", headers=auth(tokens), params={"task": "pen"})
    assert none.status_code == 422 and none.json()["detail"][0]["loc"] == ["query", "task"]
    assert client.get("/api/demos/export", headers=auth(tokens)).status_code == 422  # task required
    assert client.get("/api/demos/export", headers=auth(tokens, "demonstrator"),
                      params={"task": "door"}).status_code == 403


def test_export_as_a_minari_dataset(env, tmp_path):
    """format=minari: a zip of `<dataset_id>/data/...` that minari.load_dataset reads once it
    is unzipped into a datasets root; the id is checked and belongs to format=minari only."""
    import minari

    client, tokens, store, _ = env
    response = client.get("/api/demos/export", headers=auth(tokens), params={
        "task": "door", "ids": "2,1", "format": "minari", "dataset_id": "lab/door/picked-v3"})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    assert response.headers["content-disposition"] == 'attachment; filename="door-demos.zip"'
    with zipfile.ZipFile(io.BytesIO(response.content)) as archive:
        assert sorted(archive.namelist()) == ["lab/door/picked-v3/data/main_data.hdf5",
                                              "lab/door/picked-v3/data/metadata.json"]
        archive.extractall(tmp_path)
    dataset = minari.MinariDataset(tmp_path / "lab/door/picked-v3/data")
    assert dataset.id == "lab/door/picked-v3" and dataset.env_spec.id == "AdroitHandDoor-v1"
    for demo_id, episode in zip((1, 2), dataset.iterate_episodes(), strict=True):
        stored = store.demos.load(demo_id)
        np.testing.assert_array_equal(episode.observations[:-1], stored.observations)
        np.testing.assert_array_equal(episode.actions, stored.actions)
        np.testing.assert_array_equal(episode.infos["success"][1:], stored.goal_achieved)

    one = client.get("/api/demos/5/download", headers=auth(tokens), params={"format": "minari"})
    with zipfile.ZipFile(io.BytesIO(one.content)) as archive:  # the default id
        assert "dexstudio/door/demos-v0/data/metadata.json" in archive.namelist()
    for params, message in (({"format": "minari", "dataset_id": "../up"}, "bad Minari dataset id"),
                            ({"format": "npz", "dataset_id": "a/b-v0"}, "format=minari")):
        bad = client.get("/api/demos/export", headers=auth(tokens), params={"task": "door", **params})
        assert bad.status_code == 422
        assert bad.json()["detail"][0]["loc"] == ["query", "dataset_id"]
        assert message in bad.json()["detail"][0]["msg"]
    # Minari datasets import from a folder (CLI), never as an upload (libhdf5 on a token's bytes).
    upload = client.post("/api/demos/import", headers=auth(tokens), data={"task": "door"},
                         files={"file": ("door-demos.zip", response.content)})
    assert upload.status_code == 422 and "dexstudio demos import FOLDER" in upload.text


# ====================================================================== import
def test_import_is_all_or_nothing(env, tmp_path):
    client, tokens, store, _ = env
    before = store.demos.count()
    good = client.get("/api/demos/export", headers=auth(tokens),
                      params={"task": "door", "ids": "1,2", "format": "json"}).content
    created = client.post("/api/demos/import", headers=auth(tokens, "demonstrator"),
                          files={"file": ("two.json", good, "application/json")},
                          data={"task": "door", "demonstrator": "uploader", "tags": "a, b"})
    assert created.status_code == 201, created.text
    result = created.json()
    assert result["format"] == "json" and len(result["ids"]) == 2
    new = store.demos.get(result["ids"][0])
    assert new.demonstrator == "uploader" and {"a", "b"} <= set(new.tags)
    same_trajectory(store.demos.load(result["ids"][0]), store.demos.load(1))
    # A re-imported demo keeps when it was recorded, not when it was imported.
    assert [store.demos.get(i).created_at for i in result["ids"]] \
        == [store.demos.get(i).created_at for i in (1, 2)]
    body = json.loads(good)
    body["demos"][0]["meta"]["created_at"] = "yesterday"
    undated = client.post("/api/demos/import", headers=auth(tokens),
                          files={"file": ("bad.json", json.dumps(body).encode(), "application/json")},
                          data={"task": "door"})
    assert undated.status_code == 422 and "created_at" in undated.text and "yesterday" in undated.text

    # Three demos, the last with 10-d actions: nothing of the file may be stored.
    paths = [{"observations": store.demos.load(i).observations, "actions": store.demos.load(i).actions,
              "rewards": store.demos.load(i).rewards} for i in (3, 4, 5)]
    paths[2]["actions"] = paths[2]["actions"][:, :10]
    bad = client.post("/api/demos/import", headers=auth(tokens),
                      files={"file": ("bad.pickle", pickle.dumps(paths), "application/octet-stream")},
                      data={"task": "door"})
    assert bad.status_code == 422
    assert "demo 2" in bad.json()["detail"][0]["msg"]
    assert store.demos.count() == before + 2

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    hostile = client.post("/api/demos/import", headers=auth(tokens),
                          files={"file": ("x.pickle", pickle.dumps([Exploit()]), "application/octet-stream")},
                          data={"task": "door", "format": "dapg"})
    assert hostile.status_code == 422 and not marker.exists()
    unknown = client.post("/api/demos/import", headers=auth(tokens),
                          files={"file": ("two.json", good, "application/json")}, data={"task": "juggle"})
    assert unknown.status_code == 422 and unknown.json()["detail"][0]["loc"] == ["body", "task"]
    wrong_task = client.post("/api/demos/import", headers=auth(tokens),
                             files={"file": ("two.json", good, "application/json")}, data={"task": "pen"})
    assert wrong_task.status_code == 422
    garbage = client.post("/api/demos/import", headers=auth(tokens),
                          files={"file": ("x.npz", b"PK\x03\x04 not a zip", "application/zip")},
                          data={"task": "door"})
    assert garbage.status_code == 422
    assert client.post("/api/demos/import", files={"file": ("two.json", good)},
                       data={"task": "door"}).status_code == 401
    assert store.demos.count() == before + 2
    for demo_id in result["ids"]:  # leave the shared database as the other tests expect
        store.demos.delete(demo_id)


def test_oversize_upload_is_refused_and_stores_nothing(tmp_path):
    db = tmp_path / "small.sqlite"
    store = Store.open(db)
    token, _ = store.tokens.create("r", "researcher")
    with TestClient(create_app(Settings(db=db, auth=True, workers=0, max_upload_mb=0.01))) as client:
        big = io.BytesIO()
        with zipfile.ZipFile(big, "w") as archive:
            archive.writestr("x", b"0" * 20_000)
        response = client.post("/api/demos/import", headers={"Authorization": f"Bearer {token}"},
                               files={"file": ("big.npz", big.getvalue())}, data={"task": "door"})
        assert response.status_code == 413
    assert store.demos.count() == 0
    store.close()


def test_an_npz_that_inflates_past_the_limit_is_refused_unread(env, monkeypatch):
    """Hostile input: a compressed upload well under the size limit that would unpack to far
    more (a zip bomb) is refused from its members' declared sizes, before numpy reads any."""
    import numpy as np

    from backend.store import formats

    client, tokens, store, _ = env
    before = store.demos.count()
    monkeypatch.setattr(formats, "MAX_NPZ_UNPACKED_BYTES", 4 * 1024**2)
    bomb = io.BytesIO()
    np.savez_compressed(bomb, observations=np.zeros((80_000, 39)))  # 25 MB of zeros
    assert len(bomb.getvalue()) < 100_000
    read = []
    monkeypatch.setattr(np, "load", lambda *a, **k: read.append(a) or pytest.fail("read"))
    response = client.post("/api/demos/import", headers=auth(tokens),
                           files={"file": ("bomb.npz", bomb.getvalue(), "application/zip")},
                           data={"task": "door", "format": "npz"})
    assert response.status_code == 422, response.text
    assert "unpacked" in response.text and str(4 * 1024**2) in response.text
    assert read == [] and store.demos.count() == before


# ====================================================================== patch / delete
def test_patch_tags_and_notes(env):
    client, tokens, store, _ = env
    response = client.patch("/api/demos/4", headers=auth(tokens), json={"tags": ["clean", "fast"], "notes": "good"})
    assert response.status_code == 200 and response.json()["tags"] == ["clean", "fast"]
    assert store.demos.get(4).notes == "good"
    only_notes = client.patch("/api/demos/4", headers=auth(tokens), json={"notes": "better"}).json()
    assert only_notes["tags"] == ["clean", "fast"] and only_notes["notes"] == "better"
    assert client.patch("/api/demos/4", headers=auth(tokens), json={"colour": "red"}).status_code == 422
    assert client.patch("/api/demos/4", headers=auth(tokens, "demonstrator"), json={"notes": "x"}).status_code == 403
    assert client.patch("/api/demos/9999", headers=auth(tokens), json={"notes": "x"}).status_code == 404
    tagged = client.get("/api/demos", headers=auth(tokens), params={"tag": "clean"}).json()
    assert [d["id"] for d in tagged["demos"]] == [4]
    client.patch("/api/demos/4", headers=auth(tokens), json={"tags": ["dapg"], "notes": ""})


def test_cookie_session_changes_need_the_csrf_header(env):
    client, tokens, store, _ = env
    login = client.get("/login", params={"token": tokens["researcher"], "next": "/demos"},
                       follow_redirects=False)
    assert login.status_code == 303 and login.headers["location"] == "/demos"
    csrf = client.cookies.get("dex_csrf")
    try:
        assert client.get("/api/demos/6").status_code == 200  # reads need no CSRF header
        refused = client.patch("/api/demos/6", json={"notes": "cookie"})
        assert refused.status_code == 403 and "x-csrf-token" in refused.json()["detail"]
        accepted = client.patch("/api/demos/6", json={"notes": "cookie"}, headers={"X-CSRF-Token": csrf})
        assert accepted.status_code == 200 and store.demos.get(6).notes == "cookie"
        cross_site = client.patch("/api/demos/6", json={"notes": "evil"},
                                  headers={"X-CSRF-Token": csrf, "Origin": "http://evil.example"})
        assert cross_site.status_code == 403 and store.demos.get(6).notes == "cookie"
    finally:
        client.cookies.clear()


def test_delete(env):
    client, tokens, store, _ = env
    (extra,) = import_demos(store, client.get("/api/demos/export", headers=auth(tokens),
                                               params={"task": "door", "ids": "1", "format": "npz"}).content,
                            "npz", "door")
    assert client.delete(f"/api/demos/{extra}", headers=auth(tokens, "demonstrator")).status_code == 403
    assert client.delete(f"/api/demos/{extra}", headers=auth(tokens)).status_code == 204
    assert client.get(f"/api/demos/{extra}", headers=auth(tokens)).status_code == 404
    assert client.get(f"/api/demos/{extra}/download", headers=auth(tokens)).status_code == 404
    assert client.delete(f"/api/demos/{extra}", headers=auth(tokens)).status_code == 404
    assert store.demos.count() == 25


def test_a_run_record_says_whether_it_has_reward_maps(env):
    """The run page reads `reward_maps` instead of keeping its own list of algorithms (it
    once waited for GAIL maps that are never written)."""
    from backend.learn.reward_maps import reward_maps_available

    client, tokens, _, run_id = env
    assert client.get(f"/api/runs/{run_id}", headers=auth(tokens)).json()["reward_maps"] is False
    available = {(algo, task) for algo in ("bc", "npg", "dapg", "airl", "gail")
                 for task in ("relocate", "door", "hammer", "pen")
                 if reward_maps_available(algo, task)}
    assert available == {("airl", "relocate")}


# ====================================================================== policies
def test_policies_list(env):
    client, tokens, _, run_id = env
    assert client.get("/api/policies", headers=auth(tokens, "demonstrator")).status_code == 403
    listed = client.get("/api/policies", headers=auth(tokens)).json()
    mine = {p["which"]: p for p in listed if p["run_id"] == run_id}
    assert set(mine) == {"final", "best"}
    final = mine["final"]
    assert (final["algo"], final["task"], final["obs_dim"], final["act_dim"]) == ("bc", "door", 39, 28)
    assert final["iteration"] == 2 and final["download"] == f"/api/policies/{run_id}/download?which=final"
    assert client.get("/api/policies", headers=auth(tokens), params={"task": "pen"}).json() == []


def test_policy_downloads_load_with_plain_torch(env, tmp_path):
    from backend.learn.export import policy_from_dict

    client, tokens, store, run_id = env
    stored, _, _ = store.runs.get_artifact(run_id, "policy_final")
    response = client.get(f"/api/policies/{run_id}/download", headers=auth(tokens))
    assert response.status_code == 200 and response.content == stored
    assert response.headers["x-policy-iteration"] == "2"
    same = client.get(f"/api/runs/{run_id}/policy", headers=auth(tokens))
    assert same.content == stored
    data = torch.load(io.BytesIO(response.content), weights_only=True)
    reference = torch.load(io.BytesIO(stored), weights_only=True)
    assert data["architecture"] == reference["architecture"]
    for key, tensor in reference["state_dict"].items():
        assert torch.equal(data["state_dict"][key], tensor), key

    script = client.get(f"/api/policies/{run_id}/download", headers=auth(tokens),
                        params={"format": "torchscript"})
    assert script.status_code == 200
    path = tmp_path / "policy.ts.pt"
    path.write_bytes(script.content)
    module = torch.jit.load(str(path))
    obs = torch.tensor(store.demos.load(1).observations[:5], dtype=torch.float32)
    expected = policy_from_dict(data)(obs.double()).float()
    torch.testing.assert_close(module(obs), expected, rtol=1e-5, atol=1e-5)
    assert module(torch.zeros(1, 39)).shape == (1, 28)

    # ONNX, in onnxruntime, and torch.export: the same mean action as our forward pass.
    onnx_file = client.get(f"/api/policies/{run_id}/download", headers=auth(tokens),
                           params={"format": "onnx", "which": "best"})
    assert onnx_file.status_code == 200
    assert onnx_file.headers["content-disposition"].endswith('-best-policy.onnx"')
    best = policy_from_dict(torch.load(io.BytesIO(store.runs.get_artifact(run_id, "policy_best")[0]),
                                       weights_only=True))
    session = onnxruntime.InferenceSession(onnx_file.content, providers=["CPUExecutionProvider"])
    [onnx_actions] = session.run(None, {"observation": obs.numpy()})
    np.testing.assert_allclose(onnx_actions, best.mean_action(obs.numpy()), rtol=0, atol=1e-5)
    exported = client.get(f"/api/runs/{run_id}/policy", headers=auth(tokens),
                          params={"format": "torch_export"})
    assert exported.headers["content-disposition"].endswith('-final-policy.pt2"')
    program = torch.export.load(io.BytesIO(exported.content)).module()
    torch.testing.assert_close(program(obs), expected, rtol=1e-5, atol=1e-5)

    for which in ("best", "latest"):
        other = client.get(f"/api/policies/{run_id}/download", headers=auth(tokens), params={"which": which})
        assert other.status_code == 200
        assert torch.load(io.BytesIO(other.content), weights_only=True)["architecture"]["obs_dim"] == 39
    assert client.get(f"/api/policies/{run_id}/download", headers=auth(tokens),
                      params={"format": "tflite"}).status_code == 422
    assert client.get("/api/policies/9999/download", headers=auth(tokens)).status_code == 404
    assert client.get(f"/api/policies/{run_id}/download", headers=auth(tokens, "demonstrator")).status_code == 403


def test_pages_and_static_assets(env):
    """The dashboard pages need a researcher session; assets are served from our server."""
    client, tokens, _, _ = env
    page = client.get("/runs?status=running", follow_redirects=False)
    assert page.status_code == 303
    assert page.headers["location"] == "/login?next=%2Fruns%3Fstatus%3Drunning"
    # The studio and the API docs come back with every parameter of their link too.
    studio = client.get("/studio?task=door&fixedDpr=0.5", follow_redirects=False)
    assert studio.headers["location"] == "/login?next=%2Fstudio%3Ftask%3Ddoor%26fixedDpr%3D0.5"
    assert client.get("/docs", follow_redirects=False).headers["location"] == "/login?next=%2Fdocs"
    login = client.get("/login", params={"token": tokens["demonstrator"],
                                         "next": "/studio?task=door&fixedDpr=0.5"},
                       follow_redirects=False)
    assert login.headers["location"] == "/studio?task=door&fixedDpr=0.5"
    client.cookies.clear()  # the rest of this test asks without a session
    plotly = client.get("/static/vendor/plotly.min.js")
    assert plotly.status_code == 200 and len(plotly.content) > 1_000_000
    assert client.get("/static/api.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/static/..%2F..%2Fpyproject.toml").status_code == 404
    assert client.get("/static/missing.js").status_code == 404
    assert client.get("/openapi.json").status_code == 401  # the schema needs a token too
    spec = client.get("/openapi.json", headers=auth(tokens, "demonstrator")).json()
    assert not {"/", "/demos", "/runs", "/compare", "/runs/{run_id}", "/demos/{demo_id}"} & set(spec["paths"])
    try:
        client.get("/login", params={"token": tokens["demonstrator"]}, follow_redirects=False)
        assert client.get("/demos").status_code == 403  # signed in, but the role is too low
        client.cookies.clear()
        client.get("/login", params={"token": tokens["researcher"]}, follow_redirects=False)
        for path in ("/", "/demos", "/demos/1", "/runs", "/runs/1", "/compare?runs=1"):
            response = client.get(path)
            assert response.status_code == 200, path
            assert "script-src 'self'" in response.headers["content-security-policy"]
            assert "cdn" not in response.text.lower()
    finally:
        client.cookies.clear()
