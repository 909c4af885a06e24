"""LeRobot export (`demos export --format lerobot`, `datasets export --format lerobot`, REST
`format=lerobot`): the folder follows the LeRobotDataset v3.0 layout.

Read with **pyarrow against the format's documented schema**, not with the `lerobot` package:
lerobot 0.4.4 requires torch < 2.11 and this project pins torch 2.13.0, so the library does not
install here. What is checked is what LeRobot's loader relies on: info.json's keys, path
templates and features; one Parquet column per non-video feature with that dtype and shape;
global `index` contiguous, `frame_index` and `timestamp` restarting per episode; episode rows
whose index ranges and video timestamps tile the data and the MP4; tasks.parquet in pandas'
index layout; stats for every feature. The frames decode (OpenCV's FFmpeg) to as many frames
as the data has rows, and the values are the stored demos' own.
"""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main
from backend.core.config import Settings
from backend.store import Store
from tests.helpers.data import door_database, role_tokens

DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                    "index": "int64", "task_index": "int64"}
ARROW_TYPES = {"float32": "float", "int64": "int64", "bool": "bool"}


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    """Two synthetic relocate takes (recorded joint states), tagged for a dataset."""
    path = tmp_path_factory.mktemp("lerobot") / "demos.sqlite"
    assert main(["demonstrate", "--task", "relocate", "--episodes", "2", "--pso", "off",
                 "--seed", "3", "--tag", "takes", "--db", str(path)]) == 0
    return path


def cli(capsys, *args: str, db) -> tuple[int, dict | None, str]:
    code = main([*args, "--db", str(db)])
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    return code, json.loads(lines[-1]) if code == 0 else None, err


def check_layout(root, *, video_key: str | None) -> dict:
    """Assert the documented v3.0 layout; return info.json."""
    info = json.loads((root / "meta" / "info.json").read_text())
    for key in ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps",
                "splits", "data_path", "video_path", "features"):
        assert key in info, key
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    features = info["features"]
    for name, dtype in DEFAULT_FEATURES.items():
        assert features[name]["dtype"] == dtype and features[name]["shape"] == [1], name
    for spec in features.values():
        assert set(spec) >= {"dtype", "shape", "names"}
    videos = [k for k, v in features.items() if v["dtype"] == "video"]
    assert videos == ([video_key] if video_key else [])
    assert (info["video_path"] is None) == (video_key is None)

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == list(range(info["total_episodes"]))
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    frames = []
    for e in episodes:
        path = root / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                               file_index=e["data/file_index"])
        frames.append(pq.read_table(path))
    data = frames[0]  # one file at this size
    columns = [k for k, v in features.items() if v["dtype"] != "video"]
    assert sorted(data.column_names) == sorted(columns)
    for name in columns:
        spec, field = features[name], data.schema.field(name)
        if spec["shape"] == [1]:
            assert str(field.type) == ARROW_TYPES[spec["dtype"]], name
        else:
            assert field.type.list_size == spec["shape"][0], name
            assert str(field.type.value_type) == ARROW_TYPES[spec["dtype"]], name
        if spec["names"] is not None:
            assert len(spec["names"]) == spec["shape"][0], name
    index = data.column("index").to_numpy()
    assert index.tolist() == list(range(info["total_frames"]))
    fps = info["fps"]
    for e in episodes:
        rows = data.slice(e["dataset_from_index"], e["length"])
        assert e["dataset_to_index"] - e["dataset_from_index"] == e["length"]
        assert set(rows.column("episode_index").to_pylist()) == {e["episode_index"]}
        assert rows.column("frame_index").to_pylist() == list(range(e["length"]))
        np.testing.assert_allclose(rows.column("timestamp").to_numpy(),
                                   np.arange(e["length"]) / fps, atol=1e-6)
        assert rows.column("next.done").to_pylist() == [False] * (e["length"] - 1) + [True]
        assert e["tasks"] == [info_task(root)]
        if video_key:
            start = e[f"videos/{video_key}/from_timestamp"]
            end = e[f"videos/{video_key}/to_timestamp"]
            assert end - start == pytest.approx(e["length"] / fps)
    assert sum(e["length"] for e in episodes) == info["total_frames"]

    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]
    assert tasks.column("task_index").to_pylist() == list(range(info["total_tasks"]))

    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert set(stats) == set(features)
    for name, values in stats.items():
        assert {"min", "max", "mean", "std", "count"} <= set(values), name
    assert stats["index"]["count"] == [info["total_frames"]]

    if video_key:
        file = root / info["video_path"].format(video_key=video_key, chunk_index=0, file_index=0)
        capture = cv2.VideoCapture(str(file))
        assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(fps)
        decoded = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            assert frame.shape == tuple(features[video_key]["shape"])
            decoded += 1
        capture.release()
        assert decoded == info["total_frames"]
        assert frame_stats_in_unit_range(stats[video_key])
    return info


def info_task(root) -> str:
    return pq.read_table(root / "meta" / "tasks.parquet").column("task").to_pylist()[0]


def frame_stats_in_unit_range(stats: dict) -> bool:
    mean = np.asarray(stats["mean"])
    return mean.shape == (3, 1, 1) and bool(((mean >= 0) & (mean <= 1)).all())


def test_cli_export_is_a_lerobot_v3_folder_with_the_stored_values(db, tmp_path, capsys):
    out = tmp_path / "relocate-lerobot"
    code, report, err = cli(capsys, "demos", "export", "--task", "relocate", "--format",
                            "lerobot", "-o", str(out), db=db)
    assert code == 0, err
    assert (report["episodes"], report["frames"], report["videos"]) == (2, 400, 1)
    info = check_layout(out, video_key="observation.images.studio")
    assert info["fps"] == 100.0 and info["robot_type"] == "adroit_hand"
    assert info["features"]["observation.state"]["names"][:3] == ["hand_qpos.0", "hand_qpos.1",
                                                                  "hand_qpos.2"]
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    store = Store.open(db)
    try:
        for episode, demo_id in enumerate((1, 2)):
            traj = store.demos.load(demo_id)
            rows = data.slice(200 * episode, traj.length)
            state = np.stack(rows.column("observation.state").to_numpy(zero_copy_only=False))
            np.testing.assert_array_equal(state, traj.observations.astype(np.float32))
            action = np.stack(rows.column("action").to_numpy(zero_copy_only=False))
            np.testing.assert_array_equal(action, traj.actions.astype(np.float32))
            np.testing.assert_array_equal(rows.column("next.success").to_numpy(zero_copy_only=False),
                                          traj.goal_achieved)
    finally:
        store.close()
    lineage = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").column(
        "dexstudio/demo_id").to_pylist()
    assert lineage == [1, 2]

    # Into an existing folder: refused by name, the folder untouched.
    before = sorted(p.name for p in out.rglob("*"))
    code, _, err = cli(capsys, "demos", "export", "--task", "relocate", "--format", "lerobot",
                       "-o", str(out), db=db)
    assert code != 0 and str(out) in err and "exists" in err
    assert sorted(p.name for p in out.rglob("*")) == before
    code, _, err = cli(capsys, "demos", "export", "--task", "relocate", "--format", "lerobot",
                       "--camera", "nope", "-o", str(tmp_path / "x"), db=db)
    assert code != 0 and "'nope'" in err and not (tmp_path / "x").exists()


def test_dataset_export_without_video(db, tmp_path, capsys):
    code, _, err = cli(capsys, "datasets", "create", "takes", "--task", "relocate",
                       "--demos", "tag:takes", db=db)
    assert code == 0, err
    out = tmp_path / "takes"
    code, report, err = cli(capsys, "datasets", "export", "takes@1", "--format", "lerobot",
                            "--no-video", "-o", str(out), db=db)
    assert code == 0, err
    assert report["dataset"] == "takes@1" and len(report["content_hash"]) == 64
    check_layout(out, video_key=None)
    assert not (out / "videos").exists()


def test_rest_export_is_the_folder_zipped(tmp_path):
    store = door_database(tmp_path / "d.sqlite", keep=2)
    tokens = role_tokens(store)
    settings = Settings(db=store.path, auth=True, workers=0)
    try:
        with TestClient(create_app(settings)) as client:
            client.headers["Authorization"] = f"Bearer {tokens['researcher']}"
            response = client.get("/api/demos/export", params={
                "task": "door", "format": "lerobot", "video": "false"})
            assert response.status_code == 200, response.text
            assert response.headers["content-disposition"].endswith('door-demos.zip"')
            with zipfile.ZipFile(io.BytesIO(response.content)) as archive:
                archive.extractall(tmp_path / "unzipped")
            info = check_layout(tmp_path / "unzipped" / "door-demos", video_key=None)
            assert info["total_episodes"] == 2
            assert info["total_frames"] == sum(store.demos.load(i).length for i in (1, 2))
            bad = client.get("/api/demos/export", params={"task": "door", "format": "lerobot",
                                                          "video": "maybe"})
            assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "video"]
    finally:
        store.close()
