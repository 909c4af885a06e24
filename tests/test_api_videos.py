"""Videos through the REST API (TestClient, auth on, real tokens, real worker in-process):
a demo's video rendered on demand and cached, a finished run's evaluation video rendered by
its worker, and a run whose rendering failed finishing anyway with the reason on record."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings
from backend.sim.sampler import SerialSampler
from backend.sim.tasks import load
from backend.store import DemoMeta, Store
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, require_shared

VIDEO = {"video_size": "64x48", "video_fps": 25.0, "run_video_episodes": 1}


def frames_of(data: bytes, tmp_path) -> list[np.ndarray]:
    path = tmp_path / "video.webm"
    path.write_bytes(data)
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (frame := capture.read())[0]:
        frames.append(frame[1])
    return frames


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """(client, tokens, store, ids): a relocate demo with joint positions (id 1), the DAPG
    door demos without them, a run with a video, one whose video failed, a queued run."""
    from tests.helpers.runs import finished_bc_run

    db = tmp_path_factory.mktemp("videos") / "videos.sqlite"
    settings = Settings(db=db, auth=True, workers=0, **VIDEO)
    store = Store.open(db)
    task = load("relocate", horizon=30)
    rng = np.random.default_rng(0)
    (traj,) = SerialSampler(task).sample(lambda o, n: rng.uniform(-1, 1, (len(o), 30)), 1,
                                         seed=0, deterministic=True)
    relocate = store.demos.add(traj, DemoMeta(task="relocate", source="synthetic"))
    door = import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    tokens = {role: store.tokens.create(f"t-{role}", role)[0]
              for role in ("demonstrator", "researcher")}
    with_video = finished_bc_run(store, settings, demos=f"ids:{door[0]},{door[1]}")
    failing = Settings(db=db, auth=True, workers=0, **{**VIDEO, "video_camera": "overhead"})
    without_video = finished_bc_run(store, failing, demos=f"ids:{door[0]}")
    from backend.api.routes.runs import build_specs
    from backend.api.schemas import RunCreate

    (queued,) = store.runs.create_many(build_specs(
        RunCreate(preset="BC", task="door", demos=f"ids:{door[0]}"), store))
    ids = {"relocate": relocate, "door": door[0], "run": with_video, "failed": without_video,
           "queued": queued}
    with TestClient(create_app(settings)) as client:
        yield client, tokens, store, ids
    store.close()


def auth(tokens, role="researcher"):
    return {"Authorization": f"Bearer {tokens[role]}"}


def test_demo_video_shows_the_recorded_states_and_is_cached(env, tmp_path):
    client, tokens, store, ids = env
    url = f"/api/demos/{ids['relocate']}/video"
    assert client.get(url).status_code == 401
    first = client.get(url, headers=auth(tokens, "demonstrator"))
    assert first.status_code == 200, first.text
    assert first.headers["content-type"] == "video/webm"
    assert first.headers["x-video-source"] == "recorded"
    frames = frames_of(first.content, tmp_path)
    assert len(frames) == int(first.headers["x-video-frames"]) == math.ceil(30 / 4)
    assert frames[0].shape == (48, 64, 3) and frames[-1].std() > 10
    cached = list((store.database.path.parent / "artifacts" / "videos").glob("demo-1-*.webm"))
    assert len(cached) == 1
    mtime = cached[0].stat().st_mtime_ns
    second = client.get(url, headers=auth(tokens))
    assert second.content == first.content and cached[0].stat().st_mtime_ns == mtime
    partial = client.get(url, headers={**auth(tokens), "Range": "bytes=0-99"})
    assert partial.status_code == 206 and len(partial.content) == 100
    other = client.get(url, headers=auth(tokens), params={"camera": "fixed", "size": "160x120"})
    assert other.status_code == 200 and frames_of(other.content, tmp_path)[0].shape == (120, 160, 3)


def test_demo_without_joint_positions_is_replayed(env, tmp_path):
    client, tokens, store, ids = env
    response = client.get(f"/api/demos/{ids['door']}/video", headers=auth(tokens))
    assert response.status_code == 200, response.text
    assert response.headers["x-video-source"] == "replayed"
    length = store.demos.get(ids["door"]).length
    assert len(frames_of(response.content, tmp_path)) == math.ceil(length / 4)


@pytest.mark.parametrize(("params", "field", "text"), [
    ({"camera": "overhead"}, "camera", "'overhead'"),
    ({"camera": "../../../etc/x"}, "camera", "'../../../etc/x'"),  # never part of a path
    ({"size": "64by48"}, "size", "'64by48'"),
    ({"size": "62x48"}, "size", "'62x48' is not offered; expected one of 160x120"),
    ({"fps": 30}, "fps", "fps 30 is not offered; expected one of 25, 50"),
    ({"fps": 0}, "fps", "greater than 0"),
])
def test_bad_video_options_are_named(env, params, field, text):
    client, tokens, _, ids = env
    response = client.get(f"/api/demos/{ids['relocate']}/video", headers=auth(tokens),
                          params=params)
    assert response.status_code == 422, response.text
    (detail,) = response.json()["detail"]
    assert detail["loc"] == ["query", field] and text in detail["msg"]


def test_missing_demo_is_404(env):
    client, tokens, _, _ = env
    response = client.get("/api/demos/999/video", headers=auth(tokens))
    assert response.status_code == 404 and "999" in response.json()["detail"]


def test_finished_run_has_its_evaluation_video(env, tmp_path):
    client, tokens, _, ids = env
    assert client.get(f"/api/runs/{ids['run']}/video/info",
                      headers=auth(tokens, "demonstrator")).status_code == 403
    info = client.get(f"/api/runs/{ids['run']}/video/info", headers=auth(tokens)).json()
    assert info["available"] and info["reason"] is None and info["episodes"] == 1
    assert len(info["successes"]) == 1 and info["seed"] == 1_000_000  # BC's eval_seed
    assert (info["width"], info["height"], info["camera"]) == (64, 48, "studio")
    response = client.get(info["url"], headers=auth(tokens))
    assert response.status_code == 200 and response.headers["content-type"] == "video/webm"
    assert response.headers["x-video-successes"] in ("0", "1")
    frames = frames_of(response.content, tmp_path)
    assert len(frames) == info["frames"] == math.ceil(200 / 4)  # door's horizon, every 4th step
    assert frames[10].std() > 10


def test_a_failed_render_does_not_fail_the_run_and_says_why(env):
    client, tokens, store, ids = env
    assert store.runs.get(ids["failed"]).status == "succeeded"
    info = client.get(f"/api/runs/{ids['failed']}/video/info", headers=auth(tokens)).json()
    assert not info["available"] and "rendering failed" in info["reason"]
    assert "'overhead'" in info["reason"]
    response = client.get(f"/api/runs/{ids['failed']}/video", headers=auth(tokens))
    assert response.status_code == 404 and "'overhead'" in response.json()["detail"]
    logs = [line["message"] for line in store.runs.logs(ids["failed"])]
    assert any("evaluation video not rendered" in line for line in logs)
    # The policies were stored before the video was attempted.
    assert client.get(f"/api/runs/{ids['failed']}/policy", headers=auth(tokens)).status_code == 200


def test_unfinished_run_says_when_its_video_comes(env):
    client, tokens, _, ids = env
    info = client.get(f"/api/runs/{ids['queued']}/video/info", headers=auth(tokens)).json()
    assert not info["available"] and "queued" in info["reason"]
    assert client.get("/api/runs/999/video/info", headers=auth(tokens)).status_code == 404
